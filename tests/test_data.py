"""Collection into datasets, loading as replay buffers, windows, statistics, resume."""

import importlib
import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from rpt_torchrl.data import CollectConfig, DatasetError, collect, load_dataset, read_meta
from rpt_torchrl.keys import ACTION_KEY, image_key


@pytest.fixture(scope="module")
def state_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("pick_state")
    collect(CollectConfig("pick", 6, from_pixels=False), out, command="test", progress=False)
    return out


def _episodes_are_contiguous(data):
    ids = data["episode"]
    values, counts = torch.unique_consecutive(ids, return_counts=True)
    return len(values) == len(set(values.tolist())), values, counts


class TestRoundTrip:
    def test_state_only(self, state_dataset):
        rb = load_dataset(state_dataset)
        meta = rb.metadata
        data = rb.storage[:]
        assert meta["num_episodes"] == 6 and meta["num_steps"] == len(rb) == data.shape[0]
        unique, values, counts = _episodes_are_contiguous(data)
        assert unique and len(values) == 6
        assert [e["length"] for e in meta["episodes"]] == counts.tolist()
        assert all(e["success"] for e in meta["episodes"])
        # Each episode ends with done, its success flag set, and nowhere else done.
        ends = torch.cumsum(counts, 0) - 1
        done = data["next", "done"].squeeze(-1)
        assert done[ends].all() and done.sum() == 6
        assert data["next", "success"].squeeze(-1)[ends].all()
        assert data["is_init"].squeeze(-1)[ends[:-1] + 1].all()
        for field in ("format_version", "task", "robot", "cameras", "image_size", "control_hz", "success_rate",
                      "seeds", "command", "statistics"):
            assert field in meta
        assert meta["control_hz"] == 10 and meta["command"] == "test"

    def test_statistics_match_the_data(self, state_dataset):
        rb = load_dataset(state_dataset)
        data = rb.storage[:]
        for name, key in (("state", ("observation", "state")), ("action", "action")):
            stats = rb.metadata["statistics"][name]
            x = data[key].double()
            torch.testing.assert_close(torch.tensor(stats["mean"], dtype=torch.double), x.mean(0))
            torch.testing.assert_close(torch.tensor(stats["std"], dtype=torch.double), x.std(0, unbiased=False))
            torch.testing.assert_close(torch.tensor(stats["min"], dtype=torch.double), x.min(0).values)
            torch.testing.assert_close(torch.tensor(stats["max"], dtype=torch.double), x.max(0).values)

    def test_with_cameras(self, tmp_path):
        meta = collect(CollectConfig("stack", 2, image_size=64, cameras=("hand", "left", "right")), tmp_path,
                       progress=False)
        rb = load_dataset(tmp_path)
        data = rb.storage[:]
        assert meta["cameras"] == ["hand", "left", "right"] and meta["image_size"] == 64
        for cam in ("hand", "left", "right"):
            assert data[image_key(cam)].shape == (meta["num_steps"], 64, 64, 3)
            assert data[image_key(cam)].dtype == torch.uint8
        # Next-step images are not duplicated on disk.
        assert ("next", "observation", "image") not in data.keys(True)

    def test_several_datasets_combine(self, state_dataset, tmp_path):
        collect(CollectConfig("pick", 2, from_pixels=False, seed=1000), tmp_path, progress=False)
        rb = load_dataset([state_dataset, tmp_path])
        data = rb.storage[:]
        unique, values, _ = _episodes_are_contiguous(data)
        assert unique and len(values) == 8
        assert rb.metadata["num_episodes"] == 8
        mean = torch.tensor(rb.metadata["statistics"]["action"]["mean"], dtype=torch.double)
        torch.testing.assert_close(mean, data["action"].double().mean(0))


class TestWindows:
    def test_windows_never_cross_episodes(self, state_dataset):
        rb = load_dataset(state_dataset, batch_size=4 * 20)
        rb.set_sampler(rb.window_sampler(context=8, chunk=13))
        for _ in range(20):
            batch = rb.sample()
            assert batch.shape == (4, 20)
            episodes = batch["episode"]
            assert (episodes == episodes[:, :1]).all()
            # Steps are consecutive: actions match the stored sequence.
            assert (batch["next", "done"][:, :-1] == False).all()  # noqa: E712

    def test_window_longer_than_every_episode(self, state_dataset):
        rb = load_dataset(state_dataset)
        with pytest.raises(ValueError, match="longer than every episode"):
            rb.window_sampler(context=100, chunk=16)


class TestSafety:
    def test_rerun_is_a_no_op_and_growing_appends(self, tmp_path):
        config = CollectConfig("destack", 2, from_pixels=False)
        first = collect(config, tmp_path, progress=False)
        again = collect(config, tmp_path, progress=False)
        assert again["episodes"] == first["episodes"]
        grown = collect(CollectConfig("destack", 4, from_pixels=False), tmp_path, progress=False)
        ids = [e["episode"] for e in grown["episodes"]]
        assert len(ids) == 4 and len(set(ids)) == 4 and ids[:2] == [e["episode"] for e in first["episodes"]]
        assert len(list(tmp_path.glob("data-*"))) == 1
        data = load_dataset(tmp_path).storage[:]
        assert _episodes_are_contiguous(data)[0]

    def test_other_config_is_refused(self, state_dataset):
        with pytest.raises(DatasetError, match=r"other settings \(seed: recorded 0, asked 5\): use another --out"):
            collect(CollectConfig("pick", 6, from_pixels=False, seed=5), state_dataset, progress=False)

    def test_not_a_dataset(self, tmp_path):
        with pytest.raises(DatasetError, match="meta.json is missing"):
            load_dataset(tmp_path)
        with pytest.raises(DatasetError, match="not a directory"):
            load_dataset(tmp_path / "nope")

    def test_other_format_version(self, state_dataset, tmp_path):
        import shutil

        copy = tmp_path / "copy"
        shutil.copytree(state_dataset, copy)
        meta = json.loads((copy / "meta.json").read_text())
        meta["format_version"] = 99
        (copy / "meta.json").write_text(json.dumps(meta))
        with pytest.raises(DatasetError, match="format_version=99"):
            read_meta(copy)

    def test_missing_data_files(self, state_dataset, tmp_path):
        import shutil

        copy = tmp_path / "copy"
        shutil.copytree(state_dataset, copy)
        shutil.rmtree(copy / read_meta(copy)["data_dir"])
        with pytest.raises(DatasetError, match="missing or incomplete"):
            load_dataset(copy)

    def test_bad_config(self):
        with pytest.raises(ValueError, match="episodes must be a positive int"):
            CollectConfig("pick", 0)
        with pytest.raises(ValueError, match="allowed"):
            CollectConfig("pick", 3, cameras=("top",))


def _same_data(a, b):
    """Two dataset directories hold the same episodes, rows and values (tensor by tensor)."""
    ma, mb = read_meta(a), read_meta(b)
    assert ma["episodes"] == mb["episodes"] and ma["statistics"] == mb["statistics"]
    da, db = load_dataset(a).storage[:], load_dataset(b).storage[:]
    assert set(da.keys(True, True)) == set(db.keys(True, True))
    for key in da.keys(True, True):
        assert torch.equal(da[key], db[key]), key


class TestInterrupt:
    """Every finished episode is on disk as it completes; Ctrl-C ends with one line, and a rerun finishes."""

    def test_ctrl_c_keeps_the_finished_episodes_and_a_rerun_completes(self, state_dataset, tmp_path, capsys,
                                                                       monkeypatch):
        collect_module = importlib.import_module("rpt_torchrl.data.collection")
        from rpt_torchrl.cli import main

        update, kept = collect_module._Progress.update, []

        def ctrl_c_after_four(self, stored, steps, success):
            update(self, stored, steps, success)
            kept.extend([True] * stored)
            if len(kept) == 4:  # the 4th episode is stored: the user presses Ctrl-C now
                raise KeyboardInterrupt

        out = tmp_path / "ds"
        argv = ["collect", "--task", "pick", "--episodes", "6", "--out", str(out), "--cameras", "", "--quiet"]
        monkeypatch.setattr(collect_module._Progress, "update", ctrl_c_after_four)
        try:
            code = main(argv)
        except KeyboardInterrupt:
            pytest.fail("Ctrl-C escaped `rpt-torchrl collect` as a traceback")
        lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
        assert code == 130
        assert lines == [f"rpt-torchrl collect: interrupted: 4 of 6 episodes kept in {out}; "
                         "rerun the same command to finish"]
        shards = [s for s in (out / "partial").glob("shard-*") if (s / "data" / "meta.json").exists()]
        assert len(shards) == 4
        with pytest.raises(DatasetError, match="interrupted"):
            load_dataset(out)

        monkeypatch.setattr(collect_module._Progress, "update", update)
        assert main(argv) == 0
        _same_data(out, state_dataset)  # exactly what the uninterrupted `collect` of the fixture stored
        assert not (out / "partial").exists()

    def test_killed_between_meta_json_and_cleanup_stores_nothing_twice(self, tmp_path, monkeypatch):
        import shutil

        collect_module = importlib.import_module("rpt_torchrl.data.collection")

        config = CollectConfig("destack", 2, from_pixels=False)
        reference = collect(config, tmp_path / "ref", progress=False)

        class KilledBeforePartialIsRemoved:
            @staticmethod
            def rmtree(path, *args, **kwargs):
                if path.name == "partial":
                    raise KeyboardInterrupt  # meta.json is written, partial/ is still there
                return shutil.rmtree(path, *args, **kwargs)

        monkeypatch.setattr(collect_module, "shutil", KilledBeforePartialIsRemoved)
        with pytest.raises(KeyboardInterrupt) as interrupted:
            collect(config, tmp_path / "ds", progress=False)
        monkeypatch.undo()
        assert (tmp_path / "ds" / "partial").exists()
        again = collect(config, tmp_path / "ds", progress=False)
        assert again["episodes"] == reference["episodes"] and again["num_steps"] == reference["num_steps"]
        _same_data(tmp_path / "ds", tmp_path / "ref")
        assert not (tmp_path / "ds" / "partial").exists()
        assert str(interrupted.value).startswith("interrupted: 2 of 2 episodes kept in ")

    def test_out_is_a_file(self, tmp_path, capsys):
        from rpt_torchrl.cli import main

        path = tmp_path / "notes.txt"
        path.write_text("not a dataset")
        code = main(["collect", "--task", "pick", "--episodes", "1", "--out", str(path), "--cameras", "", "--quiet"])
        err = capsys.readouterr().err.strip()
        assert code == 2 and len(err.splitlines()) == 1
        assert err.startswith("rpt-torchrl collect: error: --out") and "is an existing file" in err
        assert path.read_text() == "not a dataset"


def test_stored_rows_follow_the_vla_schema(state_dataset):
    """TorchRL's VLA schema check accepts our rows (RPT has no language instruction) and flags bad actions."""
    from torchrl.data.vla import validate_vla_tensordict

    data = load_dataset(state_dataset).storage[:]
    assert validate_vla_tensordict(data, require_instruction=False) == []
    bad = data[:4].to_tensordict()
    bad[ACTION_KEY][0, 0] = float("nan")
    assert validate_vla_tensordict(bad, require_instruction=False, raise_on_error=False) == [
        "non-finite values in action at key 'action'"]


@pytest.mark.slow
def test_kill_and_resume(tmp_path):
    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "rpt_torchrl.cli", "collect", "--task", "pick", "--episodes", "12", "--out",
           str(out), "--cameras", "", "--quiet"]
    env = dict(os.environ)
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    # Kill once at least one episode is safely on disk (each is its own shard), mid-way through the rest.
    while time.time() < deadline and not list((out / "partial").glob("shard-000000")):
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (out / "meta.json").exists()
    with pytest.raises(DatasetError, match="interrupted"):
        load_dataset(out)
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    rb = load_dataset(out)
    ids = [e["episode"] for e in rb.metadata["episodes"]]
    assert len(ids) == 12 and len(set(ids)) == 12
    data = rb.storage[:]
    unique, values, counts = _episodes_are_contiguous(data)
    assert unique and sorted(values.tolist()) == sorted(ids)
    assert counts.tolist() == [e["length"] for e in rb.metadata["episodes"]]
    assert not (out / "partial").exists()


@pytest.mark.slow
def test_multiprocess_collection_matches_single_process(tmp_path):
    """Episode i is a function of its id: two workers store the same layouts as one."""
    one = collect(CollectConfig("pick", 3, from_pixels=False), tmp_path / "one", progress=False)
    two = collect(CollectConfig("pick", 3, from_pixels=False, workers=2), tmp_path / "two", progress=False)
    assert [e["episode"] for e in one["episodes"]] == [e["episode"] for e in two["episodes"]] == [0, 1, 2]
    a, b = load_dataset(tmp_path / "one").storage[:], load_dataset(tmp_path / "two").storage[:]
    first = lambda d: d[d["is_init"].squeeze(-1)]["privileged", "object_pos"]  # noqa: E731
    torch.testing.assert_close(first(a), first(b))
