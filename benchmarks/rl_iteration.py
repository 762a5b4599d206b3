"""Where an RL fine-tuning iteration spends its time, on this CPU.

One env of the residual agent (``rpt-torchrl rl-finetune``) is stepped in this process with the
sampling policy, every piece timed where it runs: physics and rendering (the dm_control env),
the frozen ViT (``LatentVisionTransform``), the context window (``SensorimotorContext``), the
frozen behaviour-cloned actor and its ensemble (``BasePolicyTransform``), the rest of the
transforms, and the residual policy. Then, on the steps collected, what the learner does once per
iteration: GAE with the critic, and PPO's updates (``ppo_epochs`` passes of minibatches). The last
line scales the per-step figures to one iteration of ``--frames-per-batch`` steps over
``--workers`` env processes (which step side by side; the learner waits for them).

    python benchmarks/rl_iteration.py --policy runs/experiments/rl_finetune/pick/rpt/finetune [--steps 200]
"""

from __future__ import annotations

import argparse
import collections
import time

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from rpt_torchrl.machine import cpu_description
from rpt_torchrl.train.optim import make_optimizer


def _timed_method(owner, name: str, totals: dict[str, float], label: str) -> None:
    """Wraps ``owner.name`` so that its seconds add up in ``totals[label]``."""
    inner = getattr(owner, name)

    def wrapper(*args, **kwargs):
        start = time.perf_counter()
        try:
            return inner(*args, **kwargs)
        finally:
            totals[label] += time.perf_counter() - start

    setattr(owner, name, wrapper)


def main() -> None:
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE

    from rpt_torchrl.agents.residual import BasePolicyTransform, residual_transforms
    from rpt_torchrl.agents.rl_finetune import RLConfig, agent_networks
    from rpt_torchrl.data.format import read_meta
    from rpt_torchrl.evaluate import policy_encoder
    from rpt_torchrl.policy import SensorimotorContext, policy_env
    from rpt_torchrl.train.checkpoint import load_checkpoint
    from rpt_torchrl.train.finetune import actor_inputs, load_actor
    from rpt_torchrl.vision import LatentVisionTransform

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", required=True, help="a behaviour-cloning run (rpt-torchrl finetune)")
    parser.add_argument("--task", default="pick")
    parser.add_argument("--steps", type=int, default=200, help="env steps timed")
    parser.add_argument("--frames-per-batch", type=int, default=RLConfig.frames_per_batch)
    parser.add_argument("--workers", type=int, default=RLConfig.workers)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (rl-finetune's workers run one each)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    config = RLConfig(frames_per_batch=args.frames_per_batch, workers=args.workers)

    actor, payload = load_actor(args.policy)
    vision, loaded, _ = policy_encoder(load_checkpoint(args.policy))
    cameras, context = actor_inputs(payload)
    image_size = read_meta(payload["data"]["paths"][0]).get("image_size", 64)
    env = policy_env(args.task, encoder=vision, context_length=context, cameras=cameras, image_size=image_size,
                     image_mean=loaded["mean"], image_std=loaded["std"], episode_ids=range(10_000), seed=2_000_000,
                     transforms=lambda: residual_transforms(actor, decay=config.decay, bound=config.bound))
    policy, critic = agent_networks(actor, config)

    totals: dict[str, float] = collections.defaultdict(float)
    _timed_method(env.base_env, "_step", totals, "physics + rendering")
    labels = {LatentVisionTransform: "frozen ViT", SensorimotorContext: "context window",
              BasePolicyTransform: "frozen BC actor + ensemble"}
    for transform in env.transform:
        label = labels.get(type(transform), "other transforms")
        _timed_method(transform, "_step", totals, label)
    _timed_method(policy, "forward", totals, "residual policy")

    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        env.rollout(5, policy, break_when_any_done=False)  # warm-up: caches, first render
        totals.clear()
        start = time.perf_counter()
        data = env.rollout(args.steps, policy, break_when_any_done=False)
        elapsed = time.perf_counter() - start
    data = data[None]  # [workers = 1, T], as the collector's batches

    loss = ClipPPOLoss(policy, critic, clip_epsilon=config.clip_epsilon, entropy_bonus=False,
                       critic_coeff=config.critic_coeff, loss_critic_type="l2", normalize_advantage=True)
    advantage = GAE(gamma=config.gamma, lmbda=config.lmbda, value_network=critic)
    # the loop's optimizer, as rl_finetune builds it (no decay)
    optimizer = make_optimizer([*policy.named_parameters(), *critic.named_parameters()], lr=config.lr, weight_decay=0.0)
    start = time.perf_counter()
    with torch.no_grad():
        data = advantage(data)
    gae_s = time.perf_counter() - start
    flat = data.reshape(-1)
    updates = config.ppo_epochs * max(1, args.steps // config.minibatch_size)
    start = time.perf_counter()
    for _ in range(updates):
        batch = flat[torch.randint(len(flat), (min(config.minibatch_size, len(flat)),))]
        terms = loss(batch)
        total = sum(v for k, v in terms.items() if k.startswith("loss_"))
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
    update_s = (time.perf_counter() - start) / updates
    env.close()

    print(f"CPU: {cpu_description()}; torch threads {torch.get_num_threads()}; {args.task}, {len(cameras)} cameras at "
          f"{image_size} px, actor hidden {actor.config.hidden_dim} x {actor.config.num_blocks} blocks, "
          f"context {context}, chunk {actor.chunk_size}")
    print(f"{args.steps} env steps in {elapsed:.1f} s: {args.steps / elapsed:.1f} steps/s in one process")
    print(f"{'part':<30}{'ms / step':>10}{'share':>8}")
    measured = sum(totals.values())
    for label, seconds in sorted(totals.items(), key=lambda kv: -kv[1]):
        print(f"{label:<30}{1e3 * seconds / args.steps:>10.2f}{seconds / elapsed:>8.0%}")
    print(f"{'rollout bookkeeping':<30}{1e3 * (elapsed - measured) / args.steps:>10.2f}"
          f"{(elapsed - measured) / elapsed:>8.0%}")
    print(f"learner: GAE {1e3 * gae_s / args.steps:.3f} ms / step; one PPO update of {config.minibatch_size} "
          f"steps {1e3 * update_s:.1f} ms")
    per_iteration_collect = args.frames_per_batch / args.workers * elapsed / args.steps
    per_iteration_learn = gae_s * args.frames_per_batch / args.steps + update_s * config.updates_per_iteration
    print(f"one iteration of {args.frames_per_batch} steps over {args.workers} workers (if they had a core each): "
          f"collect {per_iteration_collect:.1f} s, learn {per_iteration_learn:.1f} s "
          f"({config.updates_per_iteration} updates): {per_iteration_learn / (per_iteration_collect + per_iteration_learn):.1%} "
          "learning")


if __name__ == "__main__":
    main()
