"""Success-rate evaluation of a policy over seeded episodes (``rpt-torchrl evaluate``)."""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import logging
import os
import pathlib
import time
from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from rpt_torchrl.atomic import write_json_atomic
from rpt_torchrl.keys import CAMERAS, EPISODE_KEY, RENDERED_KEY, SUCCESS_KEY, image_key
from rpt_torchrl.machine import machine_description
from rpt_torchrl.stats import wilson_interval

log = logging.getLogger(__name__)

EVAL_SEED = 1_000_000
"""Default base seed of evaluation episodes: far from collection seeds, so layouts are unseen."""
EXPLORATIONS = {"deterministic": ExplorationType.DETERMINISTIC, "random": ExplorationType.RANDOM}
"""The TorchRL interaction types a rollout may run under (``--exploration``)."""


def policy_exploration(actor) -> str:
    """The interaction type an actor is executed and scored under unless told: its ``default_exploration``.

    ``"random"`` for the diffusion policy (:class:`~rpt_torchrl.peers.DiffusionChunkActor`), which
    samples as Diffusion Policy does; ``"deterministic"`` for every other actor (RPT's and ACT's
    chunks do not depend on it).

    Examples:
        >>> policy_exploration(object())
        'deterministic'
    """
    exploration = getattr(actor, "default_exploration", "deterministic")
    if exploration not in EXPLORATIONS:
        raise ValueError(f"{type(actor).__name__}.default_exploration={exploration!r}: choose one of {list(EXPLORATIONS)}.")
    return exploration


def call_seed(noise_seed: int, episodes: Sequence[int], steps: Sequence[int]) -> int:
    """The torch seed of one policy call: a function of the noise seed, the episodes in the batch and their steps.

    A sampling policy then draws the same noise for the same episode at the same step however
    often the evaluation is stopped and resumed; with one worker, an episode's outcome depends
    on its seed alone.

    Examples:
        >>> call_seed(0, [3], [0]) == call_seed(0, [3], [0]) != call_seed(0, [3], [1])
        True
    """
    digest = hashlib.blake2b(repr((int(noise_seed), [int(e) for e in episodes], [int(s) for s in steps])).encode(),
                             digest_size=8).digest()
    return int.from_bytes(digest, "little") & ((1 << 63) - 1)


def run_episodes(env, policy: TensorDictModuleBase, *, episodes: int | Sequence[int], video_episodes: int = 0,
                 cameras=CAMERAS, progress: bool = False,
                 on_episode: Callable[[dict[str, Any]], None] | None = None, noise_seed: int | None = None,
                 ) -> tuple[list[dict[str, Any]], dict[int, list]]:
    """Steps a batched env (from :func:`~rpt_torchrl.policy.batched_policy_env`) until the episodes
    are done: ``episodes`` is a count ``n`` (ids ``0 … n-1``) or the ids, as the env was given
    them. Returns one record per episode, in id order, and the frames of up to
    ``video_episodes`` episodes (``{id: [step frames {camera: HxWx3}]}``): the first successful
    ones, topped up with the first failures when fewer succeed (a video shows the policy working
    where it does, and how it fails where it never does). ``on_episode(record)`` is called as
    each episode finishes (:func:`evaluate` stores it there, so a stopped evaluation resumes).
    ``noise_seed`` (a sampling policy's): torch is seeded before every policy call with
    :func:`call_seed` of it, the batch's episodes and their steps (the caller's RNG is restored)."""
    from tqdm.auto import tqdm

    wanted = set(range(episodes)) if isinstance(episodes, int) else set(episodes)

    # Not torchrl's Collector (nor Evaluator, built on it): on ParallelEnv its carrier drops the policy's state.
    results: dict[int, dict[str, Any]] = {}
    recording: dict[int, list] = {}  # frames of the episodes in flight
    kept: dict[bool, dict[int, list]] = {True: {}, False: {}}  # finished episodes' frames, by success
    running: dict[int, dict[str, Any]] = {}
    bar = tqdm(total=len(wanted), desc="evaluate", unit="ep", disable=not progress)
    td = env.reset()
    with torch.no_grad(), torch.random.fork_rng(enabled=noise_seed is not None):
        while len(results) < len(wanted):
            if noise_seed is not None:
                now = td.get(EPISODE_KEY).reshape(-1).tolist()
                torch.manual_seed(call_seed(noise_seed, now, [running[e]["steps"] if e in running else 0 for e in now]))
            td = policy(td)
            td, root = env.step_and_maybe_reset(td)
            ids = td.get(EPISODE_KEY).reshape(-1).tolist()
            success = td.get(("next", SUCCESS_KEY)).reshape(len(ids), -1).any(-1).tolist()
            done = td.get(("next", "done")).reshape(len(ids), -1).any(-1).tolist()
            rendered = td.get(("next", *RENDERED_KEY), None)  # a frame-scheduled env: only those steps have frames
            rendered = None if rendered is None else rendered.reshape(len(ids), -1).any(-1).tolist()
            for i, ep in enumerate(ids):
                if ep not in wanted or ep in results:
                    continue
                rec = running.setdefault(ep, {"episode": ep, "success": False, "steps": 0})
                rec["success"] |= bool(success[i])
                rec["steps"] += 1
                if rendered is not None:  # steps whose frames were rendered
                    rec["rendered"] = rec.get("rendered", 0) + int(rendered[i])
                if video_episodes and len(kept[True]) < video_episodes and (rendered is None or rendered[i]):
                    recording.setdefault(ep, []).append(
                        {c: td.get(("next", *image_key(c)))[i].cpu().numpy() for c in cameras})
                if done[i]:
                    results[ep] = running.pop(ep)
                    if on_episode is not None:
                        on_episode(results[ep])
                    clip, group = recording.pop(ep, None), kept[results[ep]["success"]]
                    if clip is not None and len(group) < video_episodes:
                        group[ep] = clip
                    bar.update(1)
            # Carry what the policy keeps between steps (MultiStepActorWrapper's cached chunk and
            # counter): ParallelEnv's next root holds only the env's own entries.
            for key in td.keys():
                if key != "next" and key not in root.keys():
                    root.set(key, td.get(key))
            td = root
    bar.close()
    chosen = sorted(kept[True])[:video_episodes]
    chosen += sorted(kept[False])[:video_episodes - len(chosen)]
    return [results[e] for e in sorted(results)], {ep: kept[results[ep]["success"]][ep] for ep in chosen}


def policy_encoder(payload: dict[str, Any], *, encoder: str | None = None) -> tuple[Any, dict[str, Any], dict]:
    """The frozen vision encoder a fine-tuned run's data was encoded with: ``(encoder, its file's
    record, the run's encoder identity)``; ``encoder`` names the file if it moved (checked by sha256)."""
    from rpt_torchrl.vision import load_encoder

    identity = payload["encoder"] or {}
    spec = encoder or identity.get("spec")
    if spec is None:
        raise ValueError("the run does not record its vision encoder: pass --encoder PATH (or mvp:PATH).")
    vision, loaded = load_encoder(spec, pool=identity.get("pool"))  # the pooling the data was encoded with
    if identity.get("sha256") and loaded.get("sha256") != identity["sha256"]:
        raise ValueError(f"the encoder {spec} is not the one the fine-tuning data was encoded with "
                         f"(sha256 {loaded.get('sha256', '?')[:12]} vs {identity['sha256'][:12]}): pass that encoder.")
    return vision, loaded, identity


def check_unseen(payload: dict[str, Any], *, seed: int, episodes: int) -> None:
    """Refuses evaluation seeds ``seed … seed+episodes-1`` that a run trained on: its demonstrations'
    seeds and, for an RL run, the layouts its agent practised on (``payload["rl"]["seed_ranges"]``)."""
    from rpt_torchrl.data.format import read_meta

    wanted = range(seed, seed + episodes)
    used = {e["seed"] for p in payload["data"]["paths"] for e in read_meta(p).get("episodes", []) if "seed" in e}
    clash = sorted(used & set(wanted))
    if clash:
        raise ValueError(f"evaluation seeds {seed}..{seed + episodes - 1} overlap the training demonstrations' seeds "
                         f"(e.g. {clash[:5]}): choose another --seed.")
    for low, high in payload.get("rl", {}).get("seed_ranges", []):
        if low <= wanted[-1] and wanted[0] <= high:
            raise ValueError(f"evaluation seeds {seed}..{seed + episodes - 1} overlap the layouts RL fine-tuning "
                             f"practised on ({low}..{high}): choose another --seed.")


def check_robot(meta: dict[str, Any], task: str) -> None:
    """Refuses a ``task`` of another robot than the one whose data (``meta``) the policy learned from."""
    from rpt_torchrl.envs import robot_of

    robot = robot_of(task)
    sizes = (meta.get("state_dim", 8), meta.get("action_dim", 8))
    if sizes != (robot.state_dim, robot.action_dim):
        raise ValueError(f"--task {task} runs the {robot.name.split()[0]} robot (state {robot.state_dim}, action "
                         f"{robot.action_dim}); the policy learned from {meta.get('robot', 'franka')} data (state "
                         f"{sizes[0]}, action {sizes[1]}): evaluate it on a task of its own robot.")


EPISODES_DIR = "episodes"
"""Under an evaluation's ``out``: its settings (``identity.json``) and one shard per finished episode
(:mod:`rpt_torchrl.data.shards`), so a stopped evaluation resumes where it was, and a larger
``--episodes`` runs only the new layouts."""


def finished_episodes(out: str | os.PathLike, identity: dict[str, Any]) -> dict[int, dict[str, Any]]:
    """The episode records (``{id: record}``) an earlier evaluation into ``out`` finished with ``identity``.

    Raises :class:`~rpt_torchrl.identity.SettingsMismatchError`, naming the fields, when ``out``
    holds episodes of another policy file, task, seed, executor or exploration.

    Examples:
        >>> import tempfile
        >>> finished_episodes(tempfile.mkdtemp(), {"task": "pick"})
        {}
    """
    from rpt_torchrl.data.shards import read_shards
    from rpt_torchrl.identity import check_identity

    store = pathlib.Path(out) / EPISODES_DIR
    recorded = store / "identity.json"
    if not recorded.exists():
        return {}
    check_identity(json.loads(recorded.read_text()), identity, where=store,
                   fix="pass another --out (a new folder evaluates from the first episode)")
    records, _ = read_shards(store, set())
    finished: dict[int, dict[str, Any]] = {}
    for record in records:
        finished.setdefault(record["episode"], record)
    return finished


def adopt_earlier_results(out: str | os.PathLike, identity: dict[str, Any], *,
                          checkpoint: str | os.PathLike) -> int:
    """Moves the episodes of a ``results.json`` written before evaluations kept their episodes into
    ``out/episodes``, so extending such an evaluation runs only its new layouts; returns how many.

    That file records no checkpoint digest, so its episodes are adopted only when it records the
    same task, seed, executor and exploration as ``identity`` and was written after ``checkpoint``
    last changed (the policy it evaluated is this one). Anything else adopts nothing (``0``).
    """
    out = pathlib.Path(out)
    earlier = out / "results.json"
    if (out / EPISODES_DIR / "identity.json").exists() or not earlier.exists():
        return 0
    from rpt_torchrl.identity import same_identity

    result = json.loads(earlier.read_text())
    if "episodes_run" in result or earlier.stat().st_mtime <= pathlib.Path(checkpoint).stat().st_mtime:
        return 0
    fields = [k for k in identity if k != "checkpoint_sha256"]
    if not same_identity({"exploration": "deterministic", **result}, identity, fields=fields):
        return 0
    keep = _episode_store(out, identity)
    for record in result.get("per_episode", []):
        keep(record)
    return len(result.get("per_episode", []))


def _episode_store(out: pathlib.Path, identity: dict[str, Any]) -> Callable[[dict[str, Any]], None]:
    """A writer of finished episodes into ``out/episodes`` (one shard each, written whole or not at all)."""
    from rpt_torchrl.data.shards import next_shard, write_shard

    store = out / EPISODES_DIR
    store.mkdir(parents=True, exist_ok=True)
    if not (store / "identity.json").exists():
        write_json_atomic(store / "identity.json", identity)
    index = itertools.count(next_shard(store))
    return lambda record: write_shard(store, next(index), None, record)


def evaluate(
    policy_run: str | os.PathLike,
    *,
    task: str,
    episodes: int = 50,
    seed: int = EVAL_SEED,
    out: str | os.PathLike,
    workers: int = 2,
    replan_interval: int | None = None,
    temporal_ensemble: float | None = None,
    video: int = 0,
    encoder: str | None = None,
    exploration: str | None = None,
    parallel: bool = True,
    env_options: dict[str, Any] | None = None,
    progress: bool = True,
    device: str | torch.device = "auto",
    skip_unread_frames: bool = True,
) -> dict[str, Any]:
    """Success rate of a fine-tuned actor on ``episodes`` seeded episodes, with a 95% Wilson interval.

    Episode ``i`` is seeded ``seed + i``; seeds used by the fine-tuning data are refused, so
    evaluation layouts are unseen. The vision encoder is the one the run's data was encoded
    with (its file is checked by sha256). Writes ``results.json`` and ``video`` GIFs into
    ``out``: ``episode_XXXX_success.gif`` of the first successful episodes, then
    ``episode_XXXX_failure.gif`` of the first failures when fewer succeed.

    Resumable: each finished episode is stored in ``out/episodes`` (:data:`EPISODES_DIR`) as it
    ends, so a stopped evaluation runs only the episodes it had not finished, and a larger
    ``episodes`` into the same ``out`` runs only the new layouts (episode ``i``'s outcome depends
    on its seed alone, not on which worker ran it or when). Those records are kept for the
    checkpoint file (by sha256), task, seed, executor and exploration they were run with; other
    settings are refused, naming the fields. GIFs are chosen among the episodes run this time.

    Keyword Args:
        task: the task to run.
        episodes: number of evaluation episodes.
        seed: base seed of the evaluation episodes.
        out: output directory.
        workers: env workers (``ParallelEnv`` processes; on the CPU each with its own encoder copy).
        replan_interval: actions executed per chunk (default: the chunk size, as in the paper).
        temporal_ensemble: ensemble every step's chunk with this decay instead.
        video: episodes to record, successes first.
        encoder: the encoder file if it moved since encoding (``PATH`` or ``mvp:PATH``).
        exploration: the TorchRL interaction type the rollouts run under (:data:`EXPLORATIONS`):
            ``"random"``: the diffusion policy samples its chunk (from noise seeded per episode and
            step, :func:`call_seed`); ``"deterministic"``: its chain starts from zeros instead, a point
            off the data (on pick, 100 demos, its held-out chunk error is 0.244 from zeros vs 0.097
            sampled, and it picked 0 of 50 validation layouts). RPT and ACT do not sample: the same
            either way. RL agents' ``"deterministic"`` executes their corrections' mean. Recorded in
            ``results.json``. Defaults to ``None``: the actor's own (:func:`policy_exploration`; an
            RL agent: ``"deterministic"``).
        parallel: ``ParallelEnv`` workers (``False``: ``SerialEnv``, in this process).
        env_options: further :func:`~rpt_torchrl.envs.make_env` options (``benchmarks/evaluate.py``
            runs the old rendering and reset path with them); not recorded as a setting, since
            the env's numbers are the same either way.
        progress: show a progress bar. Defaults to ``True``.
        device: ``auto``, ``cpu``, ``cuda`` or ``cuda:K`` (:func:`~rpt_torchrl.device.resolve_device`):
            where the actor runs. On CUDA the frozen ViT runs there too, once per step on the frames
            of all workers (:func:`~rpt_torchrl.policy.batched_policy_env`'s ``device``), while the
            workers render on their CPUs; on the CPU each worker encodes its own frames. Recorded in
            ``results.json``, not a setting of the evaluation. Defaults to ``"auto"`` (CUDA when there is one).
        skip_unread_frames: with open-loop chunks (no ``temporal_ensemble``), render and encode only
            the steps a query reads (the last context-length observations before each re-plan:
            :func:`~rpt_torchrl.policy.frame_schedule_for`); the outcomes are the same, the other
            steps cost physics only. GIFs then show the rendered steps. ``False`` renders every
            step (``benchmarks/evaluate.py`` compares the two). Defaults to ``True``.
    """
    from rpt_torchrl.data.format import read_meta
    from rpt_torchrl.device import resolve_device
    from rpt_torchrl.policy import batched_policy_env, frame_schedule_for, make_policy
    from rpt_torchrl.train.checkpoint import CHECKPOINT_FILE, load_checkpoint
    from rpt_torchrl.train.finetune import actor_inputs, load_actor
    from rpt_torchrl.vision.checkpoint import sha256_file
    from rpt_torchrl.viz import save_gif, side_by_side

    if exploration is not None and exploration not in EXPLORATIONS:
        raise ValueError(f"--exploration {exploration!r}: choose one of {list(EXPLORATIONS)}.")
    device = resolve_device(device)
    payload = load_checkpoint(policy_run)
    rl_agent = payload.get("kind") == "rl_finetune"
    if rl_agent:  # a residual agent on its behaviour-cloned actor
        from rpt_torchrl.agents.rl_finetune import load_rl_policy

        actor, policy, transforms, payload = load_rl_policy(payload, replan_interval=replan_interval,
                                                            temporal_ensemble=temporal_ensemble)
        temporal_ensemble = payload["rl"]["decay"]
    else:
        actor, payload = load_actor(policy_run)
        policy = make_policy(actor, chunk_size=actor.chunk_size, replan_interval=replan_interval,
                             temporal_ensemble=temporal_ensemble)
        transforms = None
    if exploration is None:
        exploration = "deterministic" if rl_agent else policy_exploration(actor)
    policy.to(device)
    vision, loaded, identity = policy_encoder(payload, encoder=encoder)
    check_unseen(payload, seed=seed, episodes=episodes)
    metas = [read_meta(p) for p in payload["data"]["paths"]]
    check_robot(metas[0], task)
    image_size = metas[0].get("image_size", loaded.get("image_size", 64))
    cameras, context_length = actor_inputs(payload)
    # an RL agent's env transforms read every step's latents (its base actor ensembles): never skipped
    schedule = frame_schedule_for(policy, context_length=context_length) if skip_unread_frames and transforms is None \
        else None
    out = pathlib.Path(out)
    checkpoint_file = pathlib.Path(policy_run)
    checkpoint_file = checkpoint_file / CHECKPOINT_FILE if checkpoint_file.is_dir() else checkpoint_file
    episode_identity = {
        "checkpoint_sha256": sha256_file(checkpoint_file),
        "task": task, "seed": seed, "replan_interval": replan_interval or actor.chunk_size,
        "temporal_ensemble": temporal_ensemble, "exploration": exploration,
    }
    adopt_earlier_results(out, episode_identity, checkpoint=checkpoint_file)
    finished = finished_episodes(out, episode_identity)
    missing = [i for i in range(episodes) if i not in finished]
    start = time.perf_counter()
    frames: dict[int, list] = {}
    if missing:
        keep = _episode_store(out, episode_identity)
        env = batched_policy_env(task, num_envs=min(workers, len(missing)), episodes=missing, seed=seed,
                                 parallel=parallel, encoder=vision, context_length=context_length, cameras=cameras,
                                 image_size=image_size, image_mean=loaded["mean"], image_std=loaded["std"],
                                 env_options=env_options, transforms=transforms, frame_schedule=schedule,
                                 # on the CPU, today's path: the workers encode their own frames side by side
                                 device=device if device.type != "cpu" else None)
        try:
            with set_exploration_type(EXPLORATIONS[exploration]):
                new, frames = run_episodes(env, policy, episodes=missing, video_episodes=video, cameras=cameras,
                                           progress=progress, noise_seed=seed if exploration == "random" else None,
                                           on_episode=lambda rec: keep({**rec, "seed": seed + rec["episode"]}))
        finally:
            env.close()
        finished.update({rec["episode"]: {**rec, "seed": seed + rec["episode"]} for rec in new})
    elapsed = time.perf_counter() - start
    records = [finished[i] for i in range(episodes)]
    successes = sum(r["success"] for r in records)
    low, high = wilson_interval(successes, len(records))
    out.mkdir(parents=True, exist_ok=True)
    videos = []
    for ep, steps in frames.items():  # successes first
        clip = side_by_side({c: [f[c] for f in steps] for c in cameras})
        outcome = "success" if finished[ep]["success"] else "failure"
        videos.append(str(save_gif(clip, out / f"episode_{ep:04d}_{outcome}.gif")))
    result = {
        "task": task, "policy": str(pathlib.Path(policy_run).resolve()),
        "method": payload.get("method", "rpt") + ("+residual_ppo" if "rl" in payload else ""),
        "base_policy": payload["rl"]["base_run"] if "rl" in payload else None,
        "init": payload["init"],
        "trainable": str(payload["trainable"]), "episodes": len(records), "successes": successes,
        "success_rate": successes / max(1, len(records)), "ci95": [low, high], "seed": seed,
        "seeds": [seed, seed + episodes - 1], "replan_interval": replan_interval or actor.chunk_size,
        "temporal_ensemble": temporal_ensemble, "exploration": exploration, "encoder": identity, "workers": workers, "device": str(device),
        "machine": machine_description(),  # a table pooling several sessions' points names each one's machine
        "frame_schedule": None if schedule is None else dataclasses.asdict(schedule),
        "steps_rendered": sum(r.get("rendered", r["steps"]) for r in records),
        "elapsed_s": round(elapsed, 1), "episodes_run": len(missing), "episodes_reused": episodes - len(missing),
        "steps": sum(r["steps"] for r in records),
        "train_demos": len(payload["demos"]["train"]), "per_episode": records, "videos": videos,
    }
    write_json_atomic(out / "results.json", result)
    return result
