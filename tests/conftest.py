import os

# Tests must not depend on which GL the machine has; the package picks one, tests only
# keep Mesa's thread count small on the 2-core CI machine.
os.environ.setdefault("LP_NUM_THREADS", "1")

import torch  # noqa: E402,F401  -- before any Mesa load, as the package itself does.

# Under pytest-xdist (`-n auto`, one worker per core) each worker gets its share of the cores:
# torch's default of every core per process would oversubscribe the machine by the worker count.
if os.environ.get("PYTEST_XDIST_WORKER_COUNT"):
    torch.set_num_threads(max(1, (os.cpu_count() or 1) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"])))

import dataclasses  # noqa: E402
import pathlib  # noqa: E402

import pytest  # noqa: E402


def write_synthetic_encoded_dataset(path: pathlib.Path, *, episodes: int = 12, length: int = 24,
                                    latent_dim: int = 16, cameras: int | tuple = 3, seed: int = 0,
                                    state_dim: int = 8, robot: str | None = None) -> pathlib.Path:
    """A small dataset in the encoded format whose latents and actions follow from the states.

    States are smooth random trajectories, actions lead the states by one step and latents are
    a fixed linear image of the state per camera (plus noise): masked tokens are predictable
    from the visible ones, so a model that learns beats predicting the mean. ``cameras`` is a
    number (unnamed cameras) or the names ``meta.json`` records; ``robot`` is recorded when given
    (another robot: its own ``state_dim``, the action's too).
    """
    from tensordict import TensorDict

    from rpt_torchrl.data.format import FORMAT_VERSION, statistics, write_json_atomic

    names = None if isinstance(cameras, int) else list(cameras)
    cameras = cameras if names is None else len(names)
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(length + 1, dtype=torch.float32)[None, :, None]
    phase = torch.rand(episodes, 1, state_dim, generator=g) * 6.28
    freq = 0.1 + 0.2 * torch.rand(episodes, 1, state_dim, generator=g)
    traj = torch.sin(freq * t + phase)  # [E, L+1, state_dim]
    state, action = traj[:, :-1], traj[:, 1:]
    proj = torch.randn(cameras, state_dim, latent_dim, generator=g)
    latent = torch.einsum("els,csd->elcd", state, proj) + 0.05 * torch.randn(episodes, length, cameras, latent_dim, generator=g)
    n = episodes * length
    data = TensorDict({
        "observation": {"state": state.reshape(n, state_dim), "latent": latent.reshape(n, cameras, latent_dim)},
        "action": action.reshape(n, state_dim),
        "episode": torch.arange(episodes).repeat_interleave(length),
        "next": {"reward": torch.cos(action.reshape(n, state_dim).mean(-1, keepdim=True))},
    }, [n])
    path.mkdir(parents=True, exist_ok=True)
    data.memmap(path / "data-0")
    meta = {
        "format_version": FORMAT_VERSION, "data_dir": "data-0", "task": "synthetic", "num_episodes": episodes,
        "num_steps": n, "min_episode_length": length, "max_episode_length": length,
        "statistics": {"state": statistics(data["observation", "state"]), "action": statistics(data["action"])},
        "encoder": {"name": "synthetic", "embed_dim": latent_dim}, "latent_dim": latent_dim,
    }
    if names is not None:
        meta["cameras"] = names
    if robot is not None:
        meta["robot"] = robot
    write_json_atomic(path / "meta.json", meta)
    return path


@pytest.fixture(scope="session")
def synthetic_encoded(tmp_path_factory) -> pathlib.Path:
    return write_synthetic_encoded_dataset(tmp_path_factory.mktemp("encoded") / "synthetic")


@dataclasses.dataclass(frozen=True)
class PickDemos:
    """What :func:`pick_demos` made: a tiny encoder and two ``pick`` demonstrations (``root / "franka"``).

    Attributes:
        root: the test's ``tmp_path``.
        encoder: the saved one-block ViT encoder (32 px images, 32-d latents).
    """

    root: pathlib.Path
    encoder: pathlib.Path

    def encode(self, name: str) -> pathlib.Path:
        """Encodes the dataset ``root / name`` with :attr:`encoder` into ``root / f"{name}_enc"`` (the CLI)."""
        from rpt_torchrl.cli import main

        out = self.root / f"{name}_enc"
        assert main(["encode", "--data", str(self.root / name), "--encoder", str(self.encoder), "--out", str(out),
                     "--quiet"]) == 0
        return out


def make_pick_demos(root: pathlib.Path) -> PickDemos:
    """A tiny ViT encoder (torch seeded with 0) and two 32 px ``pick`` demos, both in ``root``.

    The demos are made by the CLI's ``collect`` (seeds 0 and 1) in ``root / "franka"``; encode them
    (``encode("franka")``), or a dataset written beside them, with :meth:`PickDemos.encode`.
    """
    from rpt_torchrl.cli import main
    from rpt_torchrl.vision import ViTEncoder, save_encoder

    torch.manual_seed(0)
    encoder = save_encoder(root / "enc.pt", ViTEncoder(embed_dim=32, depth=1, num_heads=2, image_size=32,
                                                       patch_size=8), source={"method": "test"})
    assert main(["collect", "--task", "pick", "--episodes", "2", "--image-size", "32", "--out",
                 str(root / "franka"), "--quiet"]) == 0
    return PickDemos(root=root, encoder=encoder)


@pytest.fixture
def pick_demos(tmp_path) -> PickDemos:
    """The end-to-end tests' start: :func:`make_pick_demos` in ``tmp_path``."""
    return make_pick_demos(tmp_path)


def check_frame_schedule(make, cameras, *, steps: int = 10) -> None:
    """``make(frame_schedule=...)`` (an env factory) renders only the steps a ``FrameSchedule`` names:
    its specs hold; the rendered frames, the states and the flags are those of rendering every step
    (the same random actions); the others' frames are zeros."""
    from torchrl.envs.utils import check_env_specs

    from rpt_torchrl.envs.frames import FrameSchedule
    from rpt_torchrl.keys import RENDERED_KEY, STATE_KEY, image_key

    schedule = FrameSchedule(interval=4, context=2)
    check_env_specs(make(frame_schedule=schedule))
    rollouts = []
    for frames in (schedule, None):
        env = make(frame_schedule=frames) if frames is not None else make()
        torch.manual_seed(0)
        rollouts.append(env.rollout(steps, break_when_any_done=False))
        env.close()
    scheduled, every = rollouts
    assert RENDERED_KEY not in every.keys(True)
    flags = [scheduled[RENDERED_KEY].reshape(-1).tolist(), scheduled["next", *RENDERED_KEY].reshape(-1).tolist()]
    assert flags == [[schedule.renders(t) for t in range(steps)], [schedule.renders(t) for t in range(1, steps + 1)]]
    assert torch.equal(scheduled["next", *STATE_KEY], every["next", *STATE_KEY])
    rendered = scheduled["next", *RENDERED_KEY].reshape(-1)
    for cam in cameras:
        frames, reference = scheduled["next", *image_key(cam)], every["next", *image_key(cam)]
        assert torch.equal(frames[rendered], reference[rendered]) and not frames[~rendered].any()


def pytest_collection_modifyitems(config, items):
    # Long checks first: under pytest-xdist the tests that start last decide when the run ends, so the
    # short ones fill in around the long ones rather than after them (a stable sort keeps file order).
    # `--dist loadgroup` (pyproject addopts) hands out one test at a time, so the long ones spread over
    # every worker; xdist's default `load` sent the first quarter of the list, every long test, to one.
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
    for item in items:
        # The tiny pipeline run (minutes to build, module-scoped) is built once: its tests share a worker.
        if "tiny_run" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.xdist_group("tiny_run"))
