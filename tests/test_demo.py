"""``python -m favla.demo`` orchestration: reuses an existing dataset + checkpoint, evaluates, writes the outputs."""

from __future__ import annotations

import json
import shutil

from favla import demo


def test_demo_end_to_end_on_prebuilt_artifacts(tiny_favla_checkpoint, tmp_path, capsys):
    out = tmp_path / "demo"
    out.mkdir()
    shutil.copytree(tiny_favla_checkpoint["data"], out / "data")
    shutil.copytree(tiny_favla_checkpoint["checkpoint"], out / "checkpoint")
    assert demo.main(["--out", str(out), "--trials", "2", "--num-worlds", "2", "--max-steps", "16"]) == 0
    text = capsys.readouterr().out
    assert "reusing dataset" in text and "reusing checkpoint" in text
    assert "| static n=1 |" in text and "| adaptive N_max=4 |" in text
    res = json.loads((out / "eval.json").read_text())
    assert set(res["settings"]) == {"static n=1", "adaptive N_max=4"}
    assert (out / "frequency_trace.png").stat().st_size > 10_000
    timings = json.loads((out / "timings.json").read_text())
    assert timings["total_s"] >= timings["eval_s"] > 0
