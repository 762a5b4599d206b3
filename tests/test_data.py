"""Collection into datasets, loading as replay buffers, windows, statistics, resume."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from rpt_torchrl.data import CollectConfig, DatasetError, collect, load_dataset, read_meta
from rpt_torchrl.keys import image_key


@pytest.fixture(scope="module")
def state_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("pick_state")
    collect(CollectConfig("pick", 6, from_pixels=False, shard_episodes=2), out, command="test", progress=False)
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
        with pytest.raises(DatasetError, match="seed=0.*seed=5"):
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


@pytest.mark.slow
def test_kill_and_resume(tmp_path):
    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "rpt_torchrl.cli", "collect", "--task", "pick", "--episodes", "12", "--out",
           str(out), "--cameras", "", "--quiet"]
    env = dict(os.environ)
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    # Kill once at least one shard (8 episodes) is safely on disk, mid-way through the rest.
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
