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


def _setting(success, steps, peak):
    n = len(success)
    return {"trials": n, "successes": sum(success), "per_trial": {
        "success": success, "steps": steps, "peak_force": peak, "failure_reason": [0] * n,
        "ae_calls_per_cycle": [1.0] * n, "ae_calls_per_episode": steps}}


def test_compare_evals_counts_discordant_trials_and_bit_identity(tmp_path, capsys):
    """``experiments.compare_evals`` pairs trials by index: outcome agreement, the discordant split and its McNemar
    p, equal episode lengths, and bit identity of every per-trial record; a trial-count mismatch is an error."""
    from experiments import compare_evals

    a = _setting([True, True, False, False, True], [10, 20, 30, 40, 50], [1.0, 2.0, 3.0, 4.0, 5.0])
    b = _setting([True, False, True, True, True], [10, 21, 30, 41, 50], [1.0, 2.0, 3.0, 4.0, 5.0])
    files = {}
    for name, settings in (("a", {"static n=1": a, "adaptive N_max=4": a}), ("b", {"static n=1": b}),
                           ("same", {"static n=1": json.loads(json.dumps(a))})):
        files[name] = tmp_path / f"{name}.json"
        files[name].write_text(json.dumps({"machine": {"cpus": 2}, "settings": settings}))
    (row,) = compare_evals.main([str(files["a"]), str(files["b"])])  # only the shared setting
    assert (row["setting"], row["successes"], row["same_outcome"], row["only_a"], row["only_b"], row["same_steps"],
            row["identical"]) == ("static n=1", [3, 4], 2, 1, 2, 3, False)
    assert row["mcnemar_p"] == mcnemar_exact(1, 2)
    assert "| static n=1 | 5 | 3 / 4 | 2 | 1 / 2 |" in capsys.readouterr().out
    (same,) = compare_evals.main([str(files["a"]), str(files["same"])])
    assert same["identical"] and same["same_outcome"] == same["same_steps"] == 5
    single = tmp_path / "single.json"  # an evaluation-cache summary pairs with the other file's one setting
    single.write_text(json.dumps(b))
    (row2,) = compare_evals.main([str(files["same"]), str(single)])
    assert row2["setting"] == "static n=1" and row2["only_b"] == 2
    short = tmp_path / "short.json"
    short.write_text(json.dumps(_setting([True], [1], [1.0])))
    with pytest.raises(SystemExit, match=r"per_trial.success has 5 trials in one file and 1 in the other"):
        compare_evals.main([str(files["same"]), str(short)])
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    with pytest.raises(SystemExit, match="neither a favla.evaluate output"):
        compare_evals.main([str(files["a"]), str(bad)])


def test_n_max_sweep_adaptive_one_is_static_one(two_roots, tmp_path):
    """``experiments.n_max_sweep``: N_max = 1 schedules one AE call per cycle, the same schedule as static n = 1, so
    the two settings agree trial by trial; an N_max above the cycle is rejected with evaluate's reason; table, data
    and plot written."""
    from experiments import n_max_sweep

    a, _ = two_roots
    args = ["--checkpoint-root", str(a), "--out", str(tmp_path), "--trials", "2", "--num-worlds", "2",
            "--max-steps", "8"]
    with pytest.raises(SystemExit, match=r"--values value 99 must be in \[1, cycle length 4\].*cycle is 4 steps because H = 8"):
        n_max_sweep.main([*args, "--values", "1", "2", "99"])
    n_max_sweep.main([*args, "--values", "1", "2"])
    data = json.loads((tmp_path / "n_max_sweep.json").read_text())
    assert data["n_max"] == [1, 2] and data["cycle_length"] >= 2
    res = data["results"]["gear"]
    assert list(res) == ["static n=1", "adaptive N_max=1", "adaptive N_max=2"]
    assert res["adaptive N_max=1"]["per_trial"] == res["static n=1"]["per_trial"]
    assert res["adaptive N_max=1"]["ae_calls_per_cycle_mean"] == 1.0
    assert 1.0 <= res["adaptive N_max=2"]["ae_calls_per_cycle_mean"] <= 2.0
    assert "| gear | adaptive N_max=2 |" in (tmp_path / "n_max_sweep.md").read_text()
    assert (tmp_path / "n_max_sweep_gear.png").stat().st_size > 0
