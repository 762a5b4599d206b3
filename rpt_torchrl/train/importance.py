"""Which inputs does a fine-tuned actor use? Permutation importance on its validation windows.

A behaviour-cloning policy with a history of states and actions can fit its demonstrations
while ignoring the cameras (it extrapolates its own past actions), and then fails in closed
loop where it must find the object. The held-out BC loss with one input swapped between
samples measures how much of the fit each input carries: a camera whose permutation leaves the
loss unchanged is not used.
"""

from __future__ import annotations

import os
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.objectives import LossModule

from rpt_torchrl.keys import CONTEXT_ACTION_KEY, CONTEXT_LATENT_KEY, CONTEXT_STATE_KEY
from rpt_torchrl.train.finetune import mean_loss as finetune_mean_loss


@torch.no_grad()
def permutation_importance(
    loss_module: LossModule,
    windows: TensorDictBase,
    *,
    cameras: list[str] | tuple[str, ...],
    seed: int = 0,
    batch_size: int = 256,
    loss_key: str = "loss_bc",
) -> dict[str, float]:
    """The mean loss over ``windows`` intact and with each input permuted across windows.

    Each permuted input is the whole context history of that input taken from another window
    (one fixed permutation for every input, so the figures are comparable); the rest of each
    window, the valid-step mask and the targets, stay in place.

    Args:
        loss_module: e.g. :func:`~rpt_torchrl.train.finetune.bc_loss` of the actor.
        windows: context windows ``[N]`` (:func:`~rpt_torchrl.train.windows.context_windows`).

    Keyword Args:
        cameras: camera names, in the order of the latents' camera dimension.
        seed: seeds the permutation.
        batch_size: windows per forward pass.
        loss_key: the loss module's output entry to average.

    Returns:
        ``{"intact": loss, "all cameras": loss, "camera <name>": loss, ..., "state": loss,
        "past actions": loss}``; a loss equal to ``intact`` means the input is not used.

    Examples:
        >>> import torch
        >>> from rpt_torchrl.models import ActionChunkActor, RPTConfig, SensorimotorTransformer
        >>> from rpt_torchrl.train.finetune import bc_loss
        >>> from rpt_torchrl.train.windows import context_windows
        >>> from tensordict import TensorDict
        >>> config = RPTConfig(latent_dim=4, hidden_dim=16, num_heads=2, num_blocks=1, context_length=2)
        >>> actor = ActionChunkActor(SensorimotorTransformer(config), chunk_size=2)
        >>> data = TensorDict({("observation", "latent"): torch.randn(20, 3, 4),
        ...     ("observation", "state"): torch.randn(20, 8), "action": torch.randn(20, 8),
        ...     "episode": torch.arange(20) // 10}, [20])
        >>> windows = context_windows(data, torch.arange(20), context=2, chunk=2)
        >>> figures = permutation_importance(bc_loss(actor), windows, cameras=config.cameras)
        >>> sorted(figures)
        ['all cameras', 'camera hand', 'camera left', 'camera right', 'intact', 'past actions', 'state']
    """
    n = windows.shape[0]
    if n < 2:
        raise ValueError(f"windows has {n} window(s): permutation needs at least 2.")
    latents = windows.get(CONTEXT_LATENT_KEY)
    if latents.shape[-2] != len(cameras):
        raise ValueError(f"cameras names {len(cameras)} cameras, the latents have {latents.shape[-2]}.")
    generator = torch.Generator().manual_seed(seed)
    perm = torch.randperm(n, generator=generator)

    def mean_loss(td: TensorDictBase) -> float:
        return finetune_mean_loss(loss_module, td, batch_size=batch_size, loss_key=loss_key)

    def swapped(key, value: torch.Tensor) -> TensorDictBase:
        return windows.clone().set(key, value)

    figures = {"intact": mean_loss(windows), "all cameras": mean_loss(swapped(CONTEXT_LATENT_KEY, latents[perm]))}
    for index, camera in enumerate(cameras):
        one = latents.clone()
        one[..., index, :] = latents[perm][..., index, :]
        figures[f"camera {camera}"] = mean_loss(swapped(CONTEXT_LATENT_KEY, one))
    figures["state"] = mean_loss(swapped(CONTEXT_STATE_KEY, windows.get(CONTEXT_STATE_KEY)[perm]))
    figures["past actions"] = mean_loss(swapped(CONTEXT_ACTION_KEY, windows.get(CONTEXT_ACTION_KEY)[perm]))
    return figures


def run_importance(run: str | os.PathLike, *, seed: int = 0) -> dict[str, Any]:
    """:func:`permutation_importance` of a fine-tuning run on its own validation demonstrations.

    Args:
        run: a fine-tuning run directory (its checkpoint names the data and the validation episodes).

    Keyword Args:
        seed: seeds the permutation.

    Returns:
        ``{"run", "val_episodes", "num_windows", "loss": {input: BC loss}}``.
    """
    from rpt_torchrl.train.finetune import bc_loss, load_actor
    from rpt_torchrl.data.encoded import load_encoded
    from rpt_torchrl.train.windows import episode_windows

    actor, payload = load_actor(run)
    val_ids = torch.as_tensor(payload["demos"]["val"], dtype=torch.long)
    if not len(val_ids):
        raise ValueError(f"{run} was fine-tuned without validation episodes: there is nothing held out to probe.")
    data, _ = load_encoded(payload["data"]["paths"])
    windows = episode_windows(data, val_ids, context=actor.config.context_length, chunk=actor.chunk_size)
    figures = permutation_importance(bc_loss(actor), windows, cameras=actor.config.cameras, seed=seed)
    return {"run": str(run), "val_episodes": val_ids.tolist(), "num_windows": windows.shape[0], "loss": figures}
