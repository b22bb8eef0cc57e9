"""Episode viewers: ``sim_tasks.view`` (scripted expert or any callable) and ``favla.view`` (a trained checkpoint, with
its ν̃ / n schedule), written as a .png strip, a .gif and an .mp4 that are read back."""

from __future__ import annotations

import json

import imageio.v3 as iio
import numpy as np
import pytest
from PIL import Image

from favla import evaluate
from favla import view as favla_view
from favla.policy.loading import peek_model_config
from sim_tasks import view as sim_view


# imageio-ffmpeg starts ffmpeg through subprocess (fork + exec at once, no Python runs in the child), which JAX's
# fork hook warns about all the same.
@pytest.mark.filterwarnings(r"ignore:os\.fork\(\) was called:RuntimeWarning")
def test_sim_view_writes_a_strip_a_gif_and_an_mp4(tmp_path, capsys):
    steps, size = 12, 32
    for ext in ("png", "gif", "mp4"):
        out = tmp_path / f"usb.{ext}"
        assert sim_view.main(["--task", "usb", "--out", str(out), "--image-size", str(size), "--max-steps",
                              str(steps), "--frames", "4"]) == 0
        assert f"{steps + 1} frames" in capsys.readouterr().out  # the reset frame + one per control step
        if ext == "png":
            w, h = Image.open(out).size
            assert w == 4 * size and h > 2 * size  # head row, wrist row, force plot
            # more panels asked for than the episode has frames: each frame once, none repeated
            assert sim_view.main(["--task", "usb", "--out", str(out), "--image-size", str(size), "--max-steps",
                                  str(steps), "--frames", "40"]) == 0
            assert Image.open(out).size[0] == (steps + 1) * size
            capsys.readouterr()
        else:
            frames = iio.imread(out, index=None)
            assert frames.shape == (steps + 1, 2 * size, 2 * size, 3)  # [head | wrist] over the force plot
    for argv, flag in ((["--max-steps", "0"], "--max-steps"), (["--frames", "-1"], "--frames")):
        with pytest.raises(SystemExit) as e:
            sim_view.main(["--task", "usb", "--out", str(tmp_path / "x.png")] + argv)
        assert e.value.code == 2 and f"argument {flag}: expected an integer >= 1" in capsys.readouterr().err
    from sim_tasks import collect

    with pytest.raises(SystemExit) as e:
        collect.main(["--task", "gear", "--episodes", "0", "--out", str(tmp_path / "d")])
    assert e.value.code == 2 and "argument --episodes: expected an integer >= 1, got 0" in capsys.readouterr().err
    with pytest.raises(SystemExit, match=r"the extension must be one of \.png, \.gif, \.mp4"):
        sim_view.main(["--task", "usb", "--out", str(tmp_path / "usb.jpg")])
    with pytest.raises(SystemExit):
        sim_view.main(["--task", "usb", "--out", str(tmp_path / "x.png"), "--policy", "no_colon"])
    assert "expected module:function" in capsys.readouterr().err


def test_favla_view_replays_the_evaluated_episode_with_its_schedule(tiny_favla_checkpoint, tmp_path):
    """``favla.view`` runs the evaluation's policy on the evaluation's episode (seed s, one world): the same peak
    force and success as ``favla.evaluate --trials 1 --num-worlds 1 --seed s``; its traces are the cycles' ν̃ and
    n / N_max."""
    ck, steps, seed = str(tiny_favla_checkpoint["checkpoint"]), 16, 2
    res = favla_view.main(["--checkpoint", ck, "--out", str(tmp_path / "ep.png"), "--n-max", "2",
                           "--max-steps", str(steps), "--seed", str(seed), "--scale", "3"])
    ep, records = res["episode"], res["records"]
    assert res["setting"].label == "adaptive N_max=2"
    evaluate.main(["--checkpoint", ck, "--trials", "1", "--num-worlds", "1", "--static-n", "--n-max", "2",
                   "--max-steps", str(steps), "--seed", str(seed), "--json", str(tmp_path / "eval.json")])
    trial = json.loads((tmp_path / "eval.json").read_text())["settings"]["adaptive N_max=2"]["per_trial"]
    assert trial["peak_force"] == [ep["metrics"]["peak_force"]]
    assert trial["success"] == [ep["metrics"]["success"]]
    (t_nu, nu, _), (t_n, n, _) = ep["traces"]
    assert len(nu) == len(records) + 1 and np.all((0 <= nu) & (nu <= 1))
    np.testing.assert_array_equal(n[:-1], [int(r.n[0]) / 2 for r in records])
    np.testing.assert_array_equal(nu[:-1], np.array([r.nu[0] for r in records], np.float32).astype(float))
    size = 3 * peek_model_config(ck).image_size  # the policy's own frames, enlarged 3x
    assert ep["images"].shape[2:4] == (size, size) and Image.open(tmp_path / "ep.png").size[0] == min(8, len(ep["images"])) * size
    with pytest.raises(SystemExit, match="view: --checkpoint .*nowhere: checkpoint directory does not exist"):
        favla_view.main(["--checkpoint", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x.png")])



def test_view_refuses_a_missing_out_folder_before_the_episode_runs(tmp_path, monkeypatch, capsys):
    """Issue 41: ``sim_tasks.view`` (like ``favla.view``) to a folder that does not exist, or to a path under a file,
    is refused in one line naming ``--out`` and the fix, before any episode or checkpoint load runs."""

    def never(*a, **k):
        raise AssertionError("the episode ran before --out was checked")

    monkeypatch.setattr(sim_view, "rollout", never)
    # favla.view's checkpoint does not exist either: a check after its load would name --checkpoint instead
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    missing = tmp_path / "no" / "such"
    for out, what in ((missing / "ep.png", "does not exist"), (a_file / "ep.gif", "is a file, not a folder")):
        for main, extra in ((sim_view.main, ["--task", "usb"]),
                            (favla_view.main, ["--checkpoint", str(tmp_path / "ck")])):
            with pytest.raises(SystemExit) as e:
                main([*extra, "--out", str(out)])
            err = capsys.readouterr().err.strip().splitlines()[-1]  # argparse: the usage line, then this one
            assert e.value.code == 2 and err.endswith(
                f": error: --out {out}: folder {out.parent} {what}; create it first (mkdir -p {out.parent}) or "
                "write elsewhere"), err
    assert not missing.exists()
