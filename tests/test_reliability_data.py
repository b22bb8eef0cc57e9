"""Data integrity (issue 41): collection metadata that no crash point leaves inconsistent, ``collect --resume``,
and a validator that refuses corrupt values, duplicated episodes, foreign rates and undecodable images, with
training running the full check once per version of the files."""

from __future__ import annotations

import json
import pathlib
import shutil
import warnings

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from favla.data.lerobot import DatasetError, LeRobotDataset
from favla.data.synthetic import make_synthetic_dataset


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> pathlib.Path:
    """Two 6-frame synthetic episodes (the contract's layout), with the action limits sim_tasks.collect states."""
    root = make_synthetic_dataset(tmp_path_factory.mktemp("synth") / "ds", num_episodes=2, lengths=[6, 6],
                                  image_size=16, seed=0)
    info = json.loads((root / "meta" / "info.json").read_text())
    info["favla"].update(action_low=[-10.0] * 7, action_high=[10.0] * 7)
    (root / "meta" / "info.json").write_text(json.dumps(info))
    return root


def _copy(src: pathlib.Path, dst: pathlib.Path) -> pathlib.Path:
    return pathlib.Path(shutil.copytree(src, dst))


def _edit_info(root: pathlib.Path, **changes) -> None:
    path = root / "meta" / "info.json"
    info = json.loads(path.read_text())
    for k, v in changes.items():
        if k.startswith("favla_"):
            info["favla"][k[len("favla_"):]] = v
        else:
            info[k] = v
    path.write_text(json.dumps(info))


def _rewrite_column(root: pathlib.Path, ep: int, column: str, fn) -> None:
    path = root / "data" / "chunk-000" / f"episode_{ep:06d}.parquet"
    table = pq.read_table(path)
    i = table.schema.get_field_index(column)
    table = table.set_column(i, table.schema.field(i), fn(table.column(column)))
    pq.write_table(table, path)


def test_validator_refuses_an_extreme_action_within_its_stated_range(tmp_path, synth):
    LeRobotDataset(synth)  # the fixture itself is valid
    bad = _copy(synth, tmp_path / "big")

    def poke(col):
        rows = col.to_pylist()
        rows[3][2] = 1e30  # one value: it passed validation and training (action std 5e28) before
        return pa.array(rows, type=col.type)

    _rewrite_column(bad, 1, "action", poke)
    with pytest.raises(DatasetError, match=r"column 'action': value 1e\+30 at frame 3 \(dim 2\) is outside "
                                           r"\[-10, 10\] \(the action limits in info.json"):
        LeRobotDataset(bad)
    # without stated limits, any low-dim value beyond +-1e6 is corrupt
    _edit_info(bad, favla_action_low=None, favla_action_high=None)
    with pytest.raises(DatasetError, match=r"outside \[-1e\+06, 1e\+06\] \(any low-dim value\)"):
        LeRobotDataset(bad)


def test_validator_refuses_duplicate_episode_lines_and_foreign_rates(tmp_path, synth):
    dup = _copy(synth, tmp_path / "dup")
    lines = (dup / "meta" / "episodes.jsonl").read_text().splitlines()
    (dup / "meta" / "episodes.jsonl").write_text("\n".join(lines + lines[1:]) + "\n")
    _edit_info(dup, total_episodes=3)  # counts made to agree: only the duplicate is wrong
    with pytest.raises(DatasetError, match=r"episode_index 1 appears twice \(lines 2 and 3\)"):
        LeRobotDataset(dup)
    # a sim_tasks.collect dataset (the favla fields) must have the rates the code's timing assumes, exactly
    for changes, match in (({"fps": 15}, r"fps 15, but sim_tasks.collect data runs at 30 frames/s .*recollect it"),
                           ({"fps": 50}, r"fps 50, but sim_tasks.collect data runs at 30 frames/s"),
                           ({"fps": 0}, r"fps 0 must be a positive number of frames per second"),
                           ({"fps": "x"}, r"fps 'x' must be a positive number"),
                           ({"favla_sensor_rate_hz": 100}, r"sensor_rate_hz 100, but .* sized for 200 Hz")):
        d = _copy(synth, tmp_path / f"rate{len(list(tmp_path.iterdir()))}")
        _edit_info(d, **changes)
        with pytest.raises(DatasetError, match=match):
            LeRobotDataset(d)


def test_an_append_killed_before_info_json_reads_as_the_committed_episodes(tmp_path, synth):
    """episodes.jsonl rewritten, info.json not yet: the reader takes info.json's count (the commit point) and
    says the last entry is uncommitted; it used to refuse the whole dataset ("3 episodes but total_episodes = 2")."""
    d = _copy(synth, tmp_path / "torn")
    _edit_info(d, total_episodes=1, total_frames=6)
    with pytest.warns(UserWarning, match=r"episode 1 is not in info.json yet .* --resume"):
        ds = LeRobotDataset(d)
    assert ds.num_episodes == 1 and ds.total_frames == 6 and [e["length"] for e in ds.uncommitted] == [6]
    _edit_info(d, total_episodes=0, total_frames=0)  # two entries past the count: not an interrupted append
    with pytest.raises(DatasetError, match="2 episodes but info.json total_episodes = 0"):
        LeRobotDataset(d)


def test_short_collection_warns_and_training_verifies_once_per_file_version(tmp_path, synth, capsys):
    from favla.training import data as tdata

    d = _copy(synth, tmp_path / "short")
    _edit_info(d, favla_episodes_requested=6)
    with pytest.warns(UserWarning, match=r"2 of the 6 episodes its collection asked for"):
        ds = LeRobotDataset(d)
    _edit_info(d, favla_episodes_requested=2)
    ds = LeRobotDataset(d)
    before = sorted(p.relative_to(d) for p in d.rglob("*"))
    assert ds.verify_once() is True and ds.verify_once() is False  # cached by the files' version
    # the record lives in the project cache, keyed by the dataset's path: nothing is written into the dataset
    assert sorted(p.relative_to(d) for p in d.rglob("*")) == before
    assert ds.verify_record().is_file() and d.resolve() not in ds.verify_record().parents
    # a PNG corrupted in the middle of an episode (same file size class, new mtime): the full check runs again
    def corrupt(col):
        rows = col.to_pylist()
        rows[4]["bytes"] = rows[4]["bytes"][:20] + b"\0" * (len(rows[4]["bytes"]) - 20)
        return pa.array(rows, type=col.type)

    _rewrite_column(d, 1, "observation.images.wrist", corrupt)
    ds = LeRobotDataset(d)  # opening checks the schema and one frame per camera only
    with pytest.raises(DatasetError, match=r"episode_000001.parquet: column 'observation.images.wrist' frame 4: "
                                           r"cannot decode image"):
        ds.verify_once()
    # training runs that check before any step: it trained silently around a corrupt PNG before
    import configs
    import dataclasses

    from favla.models import config as mcfg

    cfg = dataclasses.replace(configs.get_config("demo"), data_dir=str(d), task="gear")
    with pytest.raises(DatasetError, match="frame 4: cannot decode image"):
        tdata.make_train_data(cfg, mcfg.get_model_config("favla_tiny"))


def _digest(root):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return LeRobotDataset(root).content_digest()


def test_collect_killed_between_meta_writes_resumes_to_the_uninterrupted_dataset(tmp_path, monkeypatch):
    from sim_tasks import collect

    straight = tmp_path / "straight"
    collect.collect("gear", 2, straight, image_size=16, progress=False)
    torn = tmp_path / "torn"
    real = collect._fsync_write
    calls = {"info": 0}

    def crash_before_second_info(path, data):
        if path.name == "info.json":
            calls["info"] += 1
            if calls["info"] == 3:  # 1: the empty dataset, 2: episode 0, 3: episode 1 -> killed here
                raise KeyboardInterrupt("killed between episodes.jsonl and info.json")
        real(path, data)

    monkeypatch.setattr(collect, "_fsync_write", crash_before_second_info)
    with pytest.raises(KeyboardInterrupt):
        collect.collect("gear", 2, torn, image_size=16, progress=False)
    monkeypatch.setattr(collect, "_fsync_write", real)
    with pytest.warns(UserWarning) as caught:
        ds = LeRobotDataset(torn)
    said = " ".join(str(w.message) for w in caught)
    assert "episode 1 is not in info.json yet" in said and "1 of the 2 episodes its collection asked for" in said
    assert ds.num_episodes == 1 and ds.episodes_requested == 2
    with pytest.raises(FileExistsError, match="--resume"):  # a plain rerun refuses, naming the way on
        collect.collect("gear", 2, torn, image_size=16, progress=False)
    with pytest.raises(FileExistsError, match=r"other settings \(image_size: stored 16, now 32\)"):
        collect.collect("gear", 2, torn, image_size=32, progress=False, resume=True)
    summary = collect.collect("gear", 2, torn, image_size=16, progress=False, resume=True)
    assert summary["episodes"] == 2
    assert _digest(torn) == _digest(straight)  # the same demonstrations as an uninterrupted run


def test_collect_refuses_a_bad_image_size_before_writing_anything(tmp_path, capsys, monkeypatch):
    from sim_tasks import collect

    out = tmp_path / "ds"
    with pytest.raises(SystemExit):
        collect.main(["--task", "gear", "--episodes", "1", "--out", str(out), "--image-size", "4"])
    assert "--image-size 4: expected >= 8 pixels" in capsys.readouterr().err and not out.exists()
    # a run that fails before its first episode removes the folder it made: the corrected rerun is not blocked
    def broken(*a, **k):
        raise ValueError("the scene failed to build")

    monkeypatch.setattr(collect, "run_episode", broken)
    with pytest.raises(ValueError, match="scene failed"):
        collect.collect("gear", 1, out, image_size=16, progress=False)
    assert not out.exists()


# ----------------------------------------------------------------------------- fuzzing the reader
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_JSON = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(-3, 10**9), st.floats(allow_nan=False),
                               st.text(max_size=5)),
                     lambda inner: st.lists(inner, max_size=3), max_leaves=4)
_INFO_FIELDS = ["fps", "total_episodes", "total_frames", "codebase_version", "data_path", "chunks_size",
                ("features", "observation.state", "shape"), ("features", "action", "dtype"),
                ("favla", "sensor_rate_hz"), ("favla", "action_low"), ("favla", "episodes_requested")]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                 HealthCheck.too_slow])
@given(field=st.one_of(st.none(), st.sampled_from(_INFO_FIELDS)), value=_JSON,
       line_edit=st.sampled_from(["none", "none", "drop", "dup", "length", "index", "garbage"]),
       cell=st.one_of(st.none(), st.tuples(st.sampled_from(["action", "observation.state", "observation.force"]),
                                           st.integers(0, 5), st.floats(width=32))))
def test_fuzz_reader_gives_a_dataset_error_or_valid_data(tmp_path_factory, synth, field, value, line_edit, cell):
    """Any edit of info.json, episodes.jsonl or one parquet value: ``LeRobotDataset`` raises ``DatasetError`` with
    a message, or opens a dataset whose every low-dim value is finite and within the stated bound."""
    d = _copy(synth, tmp_path_factory.mktemp("fuzz") / "ds")
    if field is not None:
        info = json.loads((d / "meta" / "info.json").read_text())
        target = info
        path = (field,) if isinstance(field, str) else field
        for k in path[:-1]:
            target = target[k]
        target[path[-1]] = value
        (d / "meta" / "info.json").write_text(json.dumps(info))
    eps_path = d / "meta" / "episodes.jsonl"
    lines = eps_path.read_text().splitlines()
    if line_edit == "drop":
        lines = lines[:1]
    elif line_edit == "dup":
        lines = lines + lines[:1]
    elif line_edit in ("length", "index"):
        e = json.loads(lines[0])
        e["length" if line_edit == "length" else "episode_index"] = value
        lines[0] = json.dumps(e)
    elif line_edit == "garbage":
        lines.append("{not json")
    eps_path.write_text("\n".join(lines) + "\n")
    if cell is not None:
        col, frame, v = cell

        def poke(c):
            rows = c.to_pylist()
            row = rows[frame]
            if isinstance(row[0], list):
                row[0][0] = v
            else:
                row[0] = v
            return pa.array(rows, type=c.type)

        _rewrite_column(d, 0, col, poke)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ds = LeRobotDataset(d)
    except DatasetError as e:
        assert str(e).strip()
        return
    for ep in range(ds.num_episodes):
        ld = ds.lowdim(ep)
        for x in (ld.state, ld.actions, ld.force):
            assert np.all(np.isfinite(x)) and np.all(np.abs(x) <= 1e6)
    assert ds.fps == 30 and ds.total_frames == sum(ds.episode_lengths)


def test_a_batch_larger_than_memory_is_refused_before_any_is_built(monkeypatch):
    """--batch-size 100000 was OOM-killed with no output; now it is one ConfigError naming the flag."""
    import configs

    from favla.models import config as mcfg
    from favla.training import data as tdata
    from favla.training.config import ConfigError

    m = mcfg.get_model_config("favla_tiny")
    per_sample = tdata.batch_bytes(1, m)
    assert per_sample >= 2 * m.image_size ** 2 * 3 * 4  # two float32 camera images at least
    monkeypatch.setattr(tdata, "available_memory_bytes", lambda: 8 * 2**30)
    cfg = configs.get_config("demo")
    tdata.check_batch_memory(cfg, m, in_flight=6)  # the demo's batch fits
    big = __import__("dataclasses").replace(cfg, batch_size=100_000)
    with pytest.raises(ConfigError, match=r"batch_size: 100000 samples need ~\d+\.\d GiB .* more than the 8.0 GiB "
                                          r"available; lower --batch-size"):
        tdata.check_batch_memory(big, m, in_flight=6)
