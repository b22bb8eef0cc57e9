"""The experiment scripts' shared machinery on the session's tiny checkpoint: the evaluation cache's checkpoint
guard and ``experiments.seed_spread`` over two training roots (2 trials, short episodes)."""

from __future__ import annotations

import json
import shutil

import pytest

from experiments import common as C
from experiments import seed_spread
from favla.policy.stats import mcnemar_exact, wilson_interval


@pytest.fixture(scope="module")
def two_roots(tiny_favla_checkpoint, tmp_path_factory):
    """Two checkpoint roots holding the same FAVLA weights as ``gear`` (copies, so they are distinct dirs)."""
    base = tmp_path_factory.mktemp("roots")
    for name in ("a", "b"):
        shutil.copytree(tiny_favla_checkpoint["checkpoint"], base / name / "gear")
    return base / "a", base / "b"


def _args(root, out):
    return C.parser("t").parse_args(["--checkpoint-root", str(root), "--out", str(out), "--trials", "2",
                                     "--num-worlds", "2", "--max-steps", "8"])


def test_evaluation_cache_rejects_another_checkpoint(two_roots, tmp_path):
    """A cached summary from a different checkpoint on this machine is re-evaluated; one whose checkpoint is not
    here (committed from another clone) is read as it is."""
    a, b = two_roots
    s = C.static_setting(_args(a, tmp_path), 1, 4)
    cache = tmp_path / "evals" / "gear" / f"{C.slug(s.label)}__t2_s0_m8.json"
    cache.parent.mkdir(parents=True)
    planted = {"trials": 2, "successes": 2, "success_rate": 1.0, "marker": "planted"}
    cache.write_text(json.dumps({**planted, "checkpoint": str((tmp_path / "elsewhere" / "gear").resolve())}))
    assert C.evaluate(_args(b, tmp_path), "gear", "favla", [s])[s.label]["marker"] == "planted"
    cache.write_text(json.dumps({**planted, "checkpoint": str((a / "gear").resolve())}))
    fresh = C.evaluate(_args(b, tmp_path), "gear", "favla", [s])[s.label]
    assert "marker" not in fresh and fresh["checkpoint"] == str((b / "gear").resolve()) and fresh["trials"] == 2
    # and the cache now holds b's evaluation, which a second call reads back
    assert C.evaluate(_args(b, tmp_path), "gear", "favla", [s])[s.label] == fresh


def test_seed_spread_pools_runs(two_roots, tmp_path):
    a, b = two_roots
    common = ["--tasks", "gear", "--methods", "FAVLA", "--trials", "2", "--num-worlds", "2", "--max-steps", "8",
              "--out", str(tmp_path)]
    seed_spread.main(["--checkpoint-roots", str(a), str(b), "--favla-static", "1", *common])
    data = json.loads((tmp_path / "seed_spread.json").read_text())
    # both roots hold training seed 0, so the columns fall back to the roots' names
    assert data["labels"] == ["a", "b"]
    runs = data["results"]["FAVLA"]["gear"]
    st = data["spread"]["FAVLA"]["gear"]
    # same weights, same seeded trials: the two runs' evaluations agree trial by trial
    assert runs["a"]["per_trial"] == runs["b"]["per_trial"]
    assert st["success_std_over_runs"] == 0.0
    assert st["pooled_trials"] == 4 and st["pooled_successes"] == 2 * runs["a"]["successes"]
    assert st["pooled_ci95"] == list(wilson_interval(st["pooled_successes"], 4))
    assert (tmp_path / "evals" / "a" / "gear").is_dir() and (tmp_path / "evals" / "b" / "gear").is_dir()
    static = data["results"]["FAVLA static n=1"]["gear"]
    assert static["a"]["per_trial"] == static["b"]["per_trial"]
    assert static["a"]["ae_calls_per_cycle_mean"] == 1.0 and static["a"]["runtime"]["mode"] == "static"
    assert data["spread"]["FAVLA static n=1"]["gear"]["pooled_trials"] == 4
    pr = data["paired"]["FAVLA - FAVLA static n=1"]["gear"]
    adaptive = [data["results"]["FAVLA"]["gear"][lab]["per_trial"]["success"] for lab in ("a", "b")]
    only_adaptive = sum(u and not v for run, st in zip(adaptive, (static["a"], static["b"]))
                        for u, v in zip(run, st["per_trial"]["success"]))
    assert pr["only_first"] == only_adaptive and len(pr["diffs"]) == 2
    assert pr["mcnemar_p"] == mcnemar_exact(pr["only_first"], pr["only_second"])
    md = (tmp_path / "seed_spread.md").read_text()
    assert "| FAVLA | gear |" in md and "pooled [95% CI]" in md and "a safety stops" in md
    assert (tmp_path / "seed_spread.png").stat().st_size > 0
    with pytest.raises(SystemExit, match="--labels: expected 2 distinct labels"):
        seed_spread.main(["--checkpoint-roots", str(a), str(b), "--labels", "only", *common])
    with pytest.raises(SystemExit, match="--favla-static: n must be <= the visual cycle"):
        seed_spread.main(["--checkpoint-roots", str(a), str(b), "--favla-static", "99", *common])
    with pytest.raises(SystemExit, match="at least 2 roots"):
        seed_spread.main(["--checkpoint-roots", str(a), *common])


def test_seed_spread_labels(tmp_path):
    """Columns are named by training seed when every root has its own, else by directory, else by --labels."""
    def root(name, seed):
        d = tmp_path / name / "wipe"
        d.mkdir(parents=True)
        (d / "train_config.json").write_text(json.dumps({"train_config": {"seed": seed}}))
        return tmp_path / name

    r0, r1, r1b = root("ckpt", 0), root("s1", 1), root("again", 1)
    assert seed_spread.root_labels([r0, r1], ["wipe"], None) == ["seed 0", "seed 1"]
    assert seed_spread.root_labels([r1, r1b], ["wipe"], None) == ["s1", "again"]
    assert seed_spread.root_labels([r0, r1], ["wipe"], ["x", "y"]) == ["x", "y"]
    with pytest.raises(SystemExit, match="distinct labels"):
        seed_spread.root_labels([r0, r1], ["wipe"], ["x", "x"])


def test_mcnemar_exact():
    """Known values: no discordant pairs -> 1; 10 one way, 0 the other -> 2 / 2^10; symmetric in b and c."""
    assert mcnemar_exact(0, 0) == 1.0
    assert mcnemar_exact(10, 0) == pytest.approx(2 / 2 ** 10)
    assert mcnemar_exact(3, 7) == mcnemar_exact(7, 3) == pytest.approx(2 * (1 + 10 + 45 + 120) / 2 ** 10)
    assert mcnemar_exact(5, 5) == 1.0
    with pytest.raises(ValueError, match="discordant counts"):
        mcnemar_exact(-1, 2)
