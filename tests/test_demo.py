"""``python -m favla.demo`` orchestration: reuses an existing dataset + checkpoint, evaluates, writes the outputs."""

from __future__ import annotations

import json
import shutil

import jax
import pytest

from favla import demo


def test_demo_end_to_end_on_prebuilt_artifacts(tiny_favla_checkpoint, tmp_path, capsys):
    out = tmp_path / "demo"
    out.mkdir()
    shutil.copytree(tiny_favla_checkpoint["data"], out / "data")
    shutil.copytree(tiny_favla_checkpoint["checkpoint"], out / "checkpoint")
    assert demo.main(["--out", str(out), "--trials", "2", "--num-worlds", "2", "--max-steps", "16",
                      "--pretrained-trials", "0"]) == 0
    text = capsys.readouterr().out
    assert "reusing dataset" in text and "reusing checkpoint" in text
    assert "| static n=1 |" in text and "| adaptive N_max=4 |" in text
    res = json.loads((out / "eval.json").read_text())
    assert set(res["settings"]) == {"static n=1", "adaptive N_max=4"}
    assert (out / "frequency_trace.png").stat().st_size > 10_000
    timings = json.loads((out / "timings.json").read_text())
    assert timings["total_s"] >= timings["eval_s"] > 0


def test_committed_checkpoint_matches_its_reference_and_a_changed_one_is_refused(tmp_path):
    """The committed pretrained checkpoint gives its recorded actions under the current code; a checkpoint whose
    actions moved (here: its recorded reference shifted by 0.01) is refused with one line naming the fix."""
    ref = demo.check_pretrained(demo.PRETRAINED)
    assert "favla.train --config gear" in ref["recipe"] and len(ref["data_content_digest"]) == 16
    moved = tmp_path / "moved"
    shutil.copytree(demo.PRETRAINED, moved)
    rec = json.loads((moved / demo.REFERENCE_FILE).read_text())
    rec["reference_actions"][0][0][0] += 0.01
    (moved / demo.REFERENCE_FILE).write_text(json.dumps(rec))
    with pytest.raises(SystemExit, match=r"differ from the recorded ones by 0\.01.* retrain it with the recipe"):
        demo.check_pretrained(moved)
    (moved / demo.REFERENCE_FILE).unlink()
    with pytest.raises(SystemExit, match=r"reference.json: missing"):
        demo.check_pretrained(moved)


def test_export_for_inference_drops_the_optimizer_state_and_refuses_to_overwrite(tiny_favla_checkpoint, tmp_path):
    from favla.training import checkpoint as ckpt

    out = ckpt.export_for_inference(tiny_favla_checkpoint["checkpoint"], tmp_path / "exported")
    (step,) = ckpt.checkpoint_steps(out)
    assert not (out / str(step) / "train_state").exists() and ckpt.verify_step(out / str(step))
    a = ckpt.load_for_inference(tiny_favla_checkpoint["checkpoint"])[0]
    b = ckpt.load_for_inference(out)[0]
    assert all(bool((x == y).all()) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
    with pytest.raises(ckpt.CheckpointError, match="already exists"):
        ckpt.export_for_inference(tiny_favla_checkpoint["checkpoint"], out)
