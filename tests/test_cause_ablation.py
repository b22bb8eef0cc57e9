"""experiments.cause_ablation: job grid, tune/report splits, pooling and paired tests (no training, no sim)."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from experiments import cause_ablation as ca


def _args(tmp_path, *extra):
    return ca.parse_args(["--root", str(tmp_path), "--tasks", "gear", "--seeds", "0", "1", "--recipes", "base",
                          "delay", "--modes", "act", "none", "--stages", "train", "eval", *extra])


def test_jobs_recipes_splits_and_order(tmp_path):
    args = _args(tmp_path, "--tune-seeds", "0", "--tune-trials", "50", "--tune-static-n", "4", "--tune-first")
    jobs = ca.build_jobs(args)
    names = [j.name for j in jobs]
    # tune evaluations only of training seed 0, placed before the training jobs; report ones after
    tune = [n for n in names if n.startswith("eval_tune_")]
    assert tune == ["eval_tune_gear_favla_base_s0_act", "eval_tune_gear_favla_delay_s0_act",
                    "eval_tune_gear_favla_base_s0_none", "eval_tune_gear_favla_delay_s0_none"]
    first_train = min(i for i, n in enumerate(names) if n.startswith("train_"))
    assert max(names.index(n) for n in tune) < first_train
    assert all(names.index(n) > first_train for n in names if n.startswith("eval_report_"))
    by = {j.name: j for j in jobs}
    delay = by["train_gear_favla_delay_s1"].cmd
    assert delay[delay.index("--prefix-delay") + 1] == "3" and "--resume" not in delay  # no checkpoint yet
    assert by["train_gear_favla_base_s0"].cmd.count("--prefix-delay") == 0
    base = by["train_gear_favla_base_s0"].cmd
    assert base[base.index("--model-size") + 1] == "tiny" and base[base.index("--peak-lr") + 1] == "1e-3"
    small = {j.name: j for j in ca.build_jobs(_args(tmp_path, "--model-size", "small", "--peak-lr", "3e-4"))}
    sc = small["train_gear_favla_base_s0"].cmd
    assert sc[sc.index("--model-size") + 1] == "small" and sc[sc.index("--peak-lr") + 1] == "0.0003"
    t = by["eval_tune_gear_favla_base_s0_act"].cmd
    assert t[t.index("--trials") + 1] == "50" and t[t.index("--seed") + 1] == "1000"
    assert t[t.index("--static-n") + 1:t.index("--n-max")] == ["4"]
    r = by["eval_report_gear_favla_delay_s1_none"].cmd
    assert r[r.index("--seed") + 1] == "0" and r[r.index("--static-n") + 1:r.index("--n-max")] == ["1", "2", "4"]
    assert by["eval_report_gear_favla_delay_s1_none"].after == ("train_gear_favla_delay_s1",)


def test_overlapping_tune_and_report_episode_seeds_are_refused(tmp_path):
    with pytest.raises(SystemExit, match=r"--tune-seed 50: the tune split's episode seeds overlap"):
        ca.main(["--root", str(tmp_path), "--tune-seed", "50", "--stages", "summarize"])


def test_parse_name_round_trips_every_method_and_recipe():
    for method in ca.METHODS:
        for recipe in ca.RECIPES:
            stem = ca.eval_json(ca.pathlib.Path("r"), "wipe", method, recipe, 2, "cycles", "report").stem
            assert ca._parse_name(stem) == ("wipe", method, recipe, 2, "cycles")
    with pytest.raises(ValueError, match="expected <task>_<method>_<recipe>_s<seed>_<mode>"):
        ca._parse_name("lift_favla_base_s0_act")


def _setting(success, reasons=None):
    n = len(success)
    reasons = reasons or [0 if s else 3 for s in success]
    return {"trials": n, "success_rate": sum(success) / n, "safety_stop_rate": reasons.count(1) / n,
            "failure_code_names": ["none", "safety_stop", "timeout", "released_early"],
            "per_trial": {"success": success, "peak_force": [10.0] * n, "ae_calls_per_cycle": [1.0] * n,
                          "failure_reason": reasons}}


def _write(root, recipe, mode, seed, settings):
    f = ca.eval_json(root, "gear", "favla", recipe, seed, mode, "report")
    f.parent.mkdir(parents=True, exist_ok=True)
    f.write_text(json.dumps({"task": "gear", "settings": settings}))


def test_pooling_and_paired_tests_by_hand(tmp_path):
    T, F = True, False
    # seed 0 and 1, four trials each; static n=1 and adaptive under two rows
    _write(tmp_path, "base", "act", 0, {"static n=1": _setting([T, F, F, F]), "adaptive N_max=4": _setting([F, F, F, F])})
    _write(tmp_path, "base", "act", 1, {"static n=1": _setting([T, T, F, F]), "adaptive N_max=4": _setting([T, F, F, F])})
    _write(tmp_path, "base", "none", 0, {"static n=1": _setting([T, F, F, F]), "adaptive N_max=4": _setting([T, T, T, F])})
    _write(tmp_path, "base", "none", 1, {"static n=1": _setting([T, T, F, F]),
                                         "adaptive N_max=4 [ens=none]": _setting([T, T, T, T], [0, 0, 0, 0])})
    summ = ca.summarize(tmp_path, "report")["gear"]["favla"]["base"]
    a = summ["act"]["settings"]["adaptive N_max=4"]
    assert a["success_rate"] == 1 / 8 and a["trials"] == 8 and a["per_run"] == [0.0, 0.25]
    assert a["failure_reasons"] == {"released_early": 7}
    # act, adaptive vs static n=1 over the 8 paired trials: only adaptive 0, only static 2 -> p = 0.5
    assert a["mcnemar_vs_static_1"] == {"only_first": 0, "only_second": 2, "p": 0.5}
    rows = ca.cumulative(tmp_path, "report", "gear", "favla", [("base", "act"), ("base", "none")])
    n = rows[1]["settings"]["adaptive N_max=4"]  # the [ens=none] label suffix is folded into the setting
    assert n["success_rate"] == 7 / 8 and rows[1]["seeds"] == [0, 1]
    # none vs act, adaptive: none-only 6 (3 + 3), act-only 0 -> exact two-sided p = 2 / 2**6
    assert n["mcnemar_vs_previous"] == {"only_first": 6, "only_second": 0, "p": pytest.approx(2 / 64)}
    assert "| base + none |" in ca.cumulative_markdown(rows)
    with pytest.raises(SystemExit, match=r"no report evaluations of gear/favla for \['delay:none'\]"):
        ca.cumulative(tmp_path, "report", "gear", "favla", [("base", "act"), ("delay", "none")])


def test_runner_respects_dependencies_and_deadlines(tmp_path):
    py = sys.executable
    ok = ca.Job("collect_a", [py, "-c", "pass"], tmp_path / "markers" / "a")
    fail = ca.Job("train_b", [py, "-c", "raise SystemExit(3)"], tmp_path / "b" / "DONE", after=("collect_a",))
    dep = ca.Job("eval_c", [py, "-c", "pass"], tmp_path / "c.json", after=("train_b",))
    late = ca.Job("train_d", [py, "-c", "import time; time.sleep(30)"], tmp_path / "d" / "DONE")
    status = ca.run_jobs([ok, fail, dep, late], root=tmp_path, slots=4, deadline=60, hard_deadline=3)
    assert status["collect_a"].startswith("done") and (tmp_path / "markers" / "a").exists()
    assert status["train_b"] == "failed (3)" and status["eval_c"] == "not started (dependency failed)"
    assert status["train_d"] == "failed (deadline)" and not (tmp_path / "d" / "DONE").exists()


def test_ensemble_staleness_by_hand():
    import math

    from experiments.ensemble_staleness import staleness

    none1 = staleness(1, "none", cycle_length=4, horizon=8)
    assert none1["chunks_blended"] == 1 and none1["mean_age_steps"] == pytest.approx(1.5)  # ages 0, 1, 2, 3
    assert staleness(4, "none", cycle_length=4, horizon=8)["mean_age_steps"] == 0  # a fresh chunk every step
    act4 = staleness(4, "act", cycle_length=4, horizon=8)
    w = [math.exp(-0.01 * r) for r in range(8)]  # rank 0 = the oldest (age 7), rank 7 = the newest (age 0)
    assert act4["chunks_blended"] == 8
    assert act4["newest_weight"] == pytest.approx(w[7] / sum(w), rel=1e-5)
    assert act4["mean_age_steps"] == pytest.approx(sum(wi * (7 - r) for r, wi in enumerate(w)) / sum(w), rel=1e-5)


def test_frequency_table_keys(tmp_path):
    T, F = True, False
    for seed in (0, 1):
        _write(tmp_path, "delay", "none", seed, {"static n=1": _setting([T, F]), "static n=2": _setting([T, T]),
                                                  "adaptive N_max=4 [ens=none]": _setting([T, T])})
    summ = ca.summarize(tmp_path, "report")
    f = ca.frequency_table(summ, "gear", "favla", "delay", "none")
    assert set(f) == {"static_1", "static_2", "adaptive", "mcnemar_p_adaptive_vs_static_1", "recipe", "ensemble"}
    assert f["static_1"]["success_rate"] == 0.5 and f["adaptive"]["trials"] == 4 and f["adaptive"]["seeds"] == [0, 1]
    assert f["mcnemar_p_adaptive_vs_static_1"] == 0.5  # adaptive-only 2, static-only 0


def test_main_table_picks_favla_adaptive_and_baselines_static_1(tmp_path):
    T, F = True, False
    for method, settings in {"favla": {"static n=1": _setting([T, F]), "adaptive N_max=4 [ens=none]": _setting([T, T])},
                             "pi0": {"static n=1": _setting([F, F], [1, 3])}}.items():
        f = ca.eval_json(tmp_path, "gear", method, "base", 0, "none", "report")
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(json.dumps({"task": "gear", "settings": settings}))
    m = ca.main_table(ca.summarize(tmp_path, "report"), "gear", "base", "none")
    assert m["favla"]["setting"] == "adaptive N_max=4" and m["favla"]["success_rate"] == 1.0
    assert m["pi0"]["setting"] == "static n=1" and m["pi0"]["success_rate"] == 0.0
    assert m["pi0"]["safety_stop_rate"] == 0.5 and m["pi0"]["seeds"] == [0] and m["pi0"]["trials"] == 2
    assert ca.main_table(ca.summarize(tmp_path, "report"), "gear", "delay", "none") == {}


def test_variant_evaluations_go_to_their_own_folder(tmp_path):
    jobs = {j.name: j for j in ca.build_jobs(_args(tmp_path, "--variant", "disturb", "--splits", "report"))}
    j = jobs["eval_report_disturb_gear_favla_delay_s1_none"]
    assert j.cmd[j.cmd.index("--variant") + 1] == "disturb"
    assert j.done == tmp_path / "evals" / "report_disturb" / "gear_favla_delay_s1_none.json"
    plain = {j.name: j for j in ca.build_jobs(_args(tmp_path, "--splits", "report"))}
    assert "--variant" not in plain["eval_report_gear_favla_delay_s1_none"].cmd


def test_a_data_variant_recipe_collects_and_trains_on_its_own_dataset(tmp_path):
    args = ca.parse_args(["--root", str(tmp_path), "--tasks", "wipe", "--seeds", "0", "--recipes", "base",
                          "disturb_demos", "delay_age", "--stages", "collect", "train"])
    by = {j.name: j for j in ca.build_jobs(args)}
    assert set(by) == {"collect_wipe", "collect_wipe_disturb", "train_wipe_favla_base_s0",
                       "train_wipe_favla_disturb_demos_s0", "train_wipe_favla_delay_age_s0"}
    c = by["collect_wipe_disturb"].cmd
    assert c[c.index("--variant") + 1] == "disturb" and c[c.index("--out") + 1] == str(tmp_path / "data" / "wipe_disturb")
    assert "--variant" not in by["collect_wipe"].cmd
    t = by["train_wipe_favla_disturb_demos_s0"]
    assert t.cmd[t.cmd.index("--data-dir") + 1] == str(tmp_path / "data" / "wipe_disturb")
    assert t.after == ("collect_wipe_disturb",)
    b = by["train_wipe_favla_base_s0"]
    assert b.cmd[b.cmd.index("--data-dir") + 1] == str(tmp_path / "data" / "wipe") and b.after == ("collect_wipe",)
    a = by["train_wipe_favla_delay_age_s0"].cmd
    assert a[a.index("--model-overrides") + 1:][:2] == ["remat=False", "prefix_age_embedding=3"]


def test_component_table_adds_one_component_per_row_by_hand(tmp_path):
    T, F = True, False
    rows = {"pi0": {"static n=1": [F, F, T, F]}, "favla_adapter_only": {"static n=1": [T, F, T, F]},
            "favla": {"static n=1": [T, T, F, F], "static n=2": [F, F, F, F], "adaptive N_max=4 [ens=none]": [T, T, T, T]}}
    for method, settings in rows.items():
        for seed in (0, 1):
            f = ca.eval_json(tmp_path, "gear", method, "base", seed, "none", "report")
            f.parent.mkdir(parents=True, exist_ok=True)
            f.write_text(json.dumps({"task": "gear", "settings": {k: _setting(v) for k, v in settings.items()}}))
    t = ca.component_table(tmp_path, "report", "gear", "base", "none")
    assert [c["method"] for c in t] == ["pi0", "favla_adapter_only", "favla", "favla"]
    assert [c["setting"] for c in t] == ["static n=1", "static n=1", "static n=1", "adaptive N_max=4"]
    assert [c["success_rate"] for c in t] == [0.25, 0.5, 0.5, 1.0] and t[0]["trials"] == 8
    assert "mcnemar_vs_previous" not in t[0]
    # adapter vs pi0: adapter-only trial 0 of both seeds, pi0-only none -> 2 / 0, p = 0.5
    assert t[1]["mcnemar_vs_previous"] == {"only_first": 2, "only_second": 0, "p": 0.5}
    # favla n=1 vs adapter: trial 1 only favla, trial 2 only adapter (x2 seeds) -> 2 / 2, p = 1
    assert t[2]["mcnemar_vs_previous"] == {"only_first": 2, "only_second": 2, "p": 1.0}
    md = ca.component_markdown({"gear": t})
    assert "| + Force-Adaptive Inference | 100.0% [" in md
    with pytest.raises(SystemExit, match="no report evaluation of gear/pi0 \\(delay, none\\) at static n=1"):
        ca.component_table(tmp_path, "report", "gear", "delay", "none")


def test_release_profile_by_hand():
    from experiments import release_force as rf

    assert rf.frame_force([[3.0, 4.0, 0.0, 9.0, 9.0, 9.0], [0.0, 0.0, 1.0, 0, 0, 0], [7.0, 0, 0, 0, 0, 0]], 2) == 3.0
    assert rf.frame_force([[0.0, 0.0, 2.0, 0, 0, 0]], 0) == 2.0  # a frame without new samples keeps the first
    closed, opened = 0.034, 0.08
    a = (np.array([1.0, 5.0, 2.0, 3.0, 4.0, 0.0]), np.array([closed] * 4 + [opened] * 2))  # opens at frame 4
    b = (np.array([2.0, 1.0, 6.0, 1.0, 2.0, 0.0]), np.array([closed] * 4 + [opened] * 2))
    early = (np.ones(6), np.array([opened] * 6))  # opens at once: skipped
    r = rf.release_profile([a, b, early], before=2, after=1)
    assert r["offsets"] == [-2, -1, 0, 1] and r["episodes"] == 2 and r["skipped"] == 1
    assert r["mean_force_n"] == [4.0, 2.0, 3.0, 0.0]
    assert r["peak_before_window_n_median"] == 3.5  # peaks 5 and 2 before frame 2


def test_main_table_scale_is_what_the_evaluations_ran(tmp_path):
    T, F = True, False
    for seed in (0, 1):
        f = ca.eval_json(tmp_path, "gear", "favla", "base", seed, "none", "report")
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(json.dumps({"task": "gear", "model": "favla_small", "image_size": 96, "step": 3000,
                                 "settings": {"static n=1": _setting([T, F]), "adaptive N_max=4": _setting([T, T])}}))
    # another recipe's evaluation at another scale is not this table's
    g = ca.eval_json(tmp_path, "gear", "favla", "delay", 0, "none", "report")
    g.write_text(json.dumps({"task": "gear", "model": "favla_tiny", "image_size": 32, "step": 8000,
                             "settings": {"static n=1": _setting([T, F])}}))
    assert ca.evaluated_scale(tmp_path, "report", ["gear"], ["favla"], "base", "none") == {
        "model": ["favla_small"], "image_size": [96], "steps": [3000]}
    # the summarizing command's flags say tiny / 32 px / 8000 steps; the table reports the evaluated scale
    ca.main(["--root", str(tmp_path), "--tasks", "gear", "--methods", "favla", "--seeds", "0", "1", "--recipes", "base",
             "--modes", "none", "--splits", "report", "--stages", "summarize", "--main", "base:none"])
    scale = json.loads((tmp_path / "sim_main.json").read_text())["scale"]
    assert (scale["model_size"], scale["image_size"], scale["steps"]) == ("small", 96, 3000)


def test_force_mask_evaluations_and_their_paired_table_by_hand(tmp_path):
    jobs = {j.name: j for j in ca.build_jobs(_args(tmp_path, "--force-mask", "history", "--splits", "report",
                                                   "--variant", "disturb"))}
    j = jobs["eval_report_disturb_mask-history_gear_favla_delay_s1_none"]
    assert j.cmd[j.cmd.index("--force-mask") + 1] == "history" and j.cmd[j.cmd.index("--variant") + 1] == "disturb"
    assert j.done == tmp_path / "evals" / "report_disturb_mask-history" / "gear_favla_delay_s1_none.json"
    assert "--force-mask" not in {j.name: j for j in ca.build_jobs(_args(tmp_path))}[
        "eval_report_gear_favla_delay_s1_none"].cmd
    T, F = True, False
    plain = {"static n=1": [T, T, F, F], "adaptive N_max=4": [T, F, F, F]}
    masked = {"history": {"static n=1 [force=history]": [T, T, T, F], "adaptive N_max=4 [force=history]": [F, T, F, F]},
              "all": {"static n=1 [force=all]": [F, F, F, F], "adaptive N_max=4 [force=all]": [F, F, F, F]}}
    for seed in (0, 1):
        for folder, settings in [("report", plain)] + [(f"report_mask-{m}", s) for m, s in masked.items()]:
            f = ca.eval_json(tmp_path, "gear", "favla", "drop_force", seed, "none", folder)
            f.parent.mkdir(parents=True, exist_ok=True)
            f.write_text(json.dumps({"task": "gear", "settings": {k: _setting(v) for k, v in settings.items()}}))
    rows = ca.force_mask_table(tmp_path, "report", None, "gear", "favla", "drop_force", "none")
    assert [r["mask"] for r in rows] == ["none", "history", "all"]  # FORCE_MASKS order, the ones evaluated
    assert [r["settings"]["static n=1"]["success_rate"] for r in rows] == [0.5, 0.75, 0.0]
    assert "mcnemar_vs_previous" not in rows[0]["settings"]["static n=1"]
    # history vs unmasked, static n=1: trial 2 only masked (x2 seeds), none only unmasked -> 2 / 0, p = 0.5
    assert rows[1]["settings"]["static n=1"]["mcnemar_vs_previous"] == {"only_first": 2, "only_second": 0, "p": 0.5}
    # adaptive: trial 0 only unmasked, trial 1 only masked (x2) -> 2 / 2, p = 1
    assert rows[1]["settings"]["adaptive N_max=4"]["mcnemar_vs_previous"] == {"only_first": 2, "only_second": 2,
                                                                               "p": 1.0}
    assert rows[2]["settings"]["static n=1"]["mcnemar_vs_previous"]["only_second"] == 4
    md = ca.force_mask_markdown({"gear": rows})
    assert "| history | 75.0% [" in md and "released_early 2" in md
    with pytest.raises(SystemExit, match=r"no evaluation of gear/favla \(base, none\) under a force mask"):
        _write(tmp_path, "base", "none", 0, {"static n=1": _setting([T])})
        ca.force_mask_table(tmp_path, "report", None, "gear", "favla", "base", "none")
