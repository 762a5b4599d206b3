"""Diffusion Policy (Chi et al., 2023) on RPT's inputs: TorchRL's ``DiffusionActor`` and ``DiffusionBCLoss``.

TorchRL's: :class:`~torchrl.modules.DiffusionActor` (a fixed linear-β DDPM whose reverse chain
runs at inference) and :class:`~torchrl.objectives.DiffusionBCLoss` (ε-prediction MSE). Ours:
the config, the score network for a flattened chunk, the input adapter
(:class:`~rpt_torchrl.peers.inputs.PeerInputs`), the TensorDict actor, the loss wrapper that
feeds ``DiffusionBCLoss`` the fine-tuning batches with the padded chunk steps excluded, and an
optional DDIM sampler (:func:`reverse_chain`, ``sampler="ddim"``) on TorchRL's schedule and
score network, the fewer-step sampler Diffusion Policy evaluates with.

Which chunk is executed: a sampled one. :class:`DiffusionChunkActor` is evaluated and scored
under TorchRL's ``RANDOM`` interaction type (its ``default_exploration``), as Diffusion Policy
runs. Under ``DETERMINISTIC`` the chain starts from zeros and adds no noise; in ``H·A = 128``
dimensions zero is far from where the prior's samples lie, and once the score network is
trained that chunk ends off the data: on pick (100 demos, 16 128 steps, squared cosine, DDIM 10)
its held-out BC loss is 0.244 against 0.097 sampled, and it picked 0 of 50 validation layouts
where sampling picks about 40% (``results/diffusion_sampler/pick_16x/``). Trained briefly
(1008 steps, ``results/diffusion_sampler/pick/``) the order was the reverse: zeros 0.54,
samples 220 with TorchRL's unclipped chain, which is why the clean estimate is clipped.

The DDPM samples one flat vector, so a chunk ``[H, A]`` is diffused as ``H·A`` numbers.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import InteractionType, interaction_type
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import DiffusionActor
from torchrl.objectives import DiffusionBCLoss

from rpt_torchrl.keys import ACTION_DIM, CHUNK_KEY, CONTEXT_LATENT_KEY, CONTEXT_STATE_KEY, STATE_DIM
from rpt_torchrl.peers.inputs import PeerChunkActor, PeerChunkLoss, PeerInputs, check_positive


MAX_TERMINAL_ALPHA_BAR = 0.01
"""The most signal ``ᾱ_T`` a schedule may leave at its last step (DDPM's 1000 steps leave 4e-5)."""
SAMPLERS = ("ddpm", "ddim")
"""``ddpm``: ``DiffusionActor``'s own chain, every step; ``ddim``: :func:`reverse_chain`."""
RECORD_DEFAULTS = {"sampler": "ddpm", "schedule": "linear"}
"""What a checkpoint's config record without these fields ran (the defaults until 2026-12-24)."""
SCHEDULES = ("linear", "squaredcos")
"""``linear``: ``DiffusionActor``'s β from ``beta_start`` to ``beta_end``; ``squaredcos``: Diffusion
Policy's squared-cosine ᾱ (Nichol & Dhariwal, 2021), :func:`squared_cosine_betas`."""


def squared_cosine_betas(num_steps: int, *, offset: float = 0.008, max_beta: float = 0.999) -> torch.Tensor:
    """The β of the squared-cosine schedule, ``ᾱ(t) = f(t) / f(0)`` with ``f(t) = cos²(π/2 · (t/T + s) / (1 + s))``: float64 ``[T]``.

    Each ``β_t = 1 - ᾱ(t+1)/ᾱ(t)`` is capped at ``max_beta``, as in Improved DDPM and Diffusion Policy.

    Examples:
        >>> betas = squared_cosine_betas(100)
        >>> betas.shape, bool((betas[1:] >= betas[:-1]).all()), round(float(betas[-1]), 3)
        (torch.Size([100]), True, 0.999)
    """
    t = torch.arange(num_steps + 1, dtype=torch.float64) / num_steps
    alpha_bar = torch.cos((t + offset) / (1 + offset) * math.pi / 2) ** 2
    return (1 - alpha_bar[1:] / alpha_bar[:-1]).clamp(max=max_beta)



@dataclasses.dataclass
class DiffusionConfig:
    """The diffusion policy's hyper-parameters; the defaults fit a 2-core CPU (~4M weights on 3 × 384-dim latents).

    The paper's (Diffusion Policy, Chi et al. 2023, CNN variant): a 1-D temporal-convolution
    U-Net with channels ``(256, 512, 1024)``, FiLM conditioning, a 128-dim step embedding and
    100 DDPM steps with a squared-cosine schedule (TorchRL's DDPM is linear-β only). Here the
    score network is a residual MLP with FiLM conditioning (:class:`ChunkScoreNetwork`).

    The schedule must end in noise, since the reverse chain starts from ``N(0, I)``: the
    config refuses ``ᾱ_T = ∏(1 - β_t) > 0.01``. ``DiffusionActor``'s own defaults (β from
    ``1e-4`` to ``0.02``) are DDPM's 1000-step schedule; over 100 steps they leave
    ``ᾱ_T ≈ 0.36`` (the last noised chunk still 60% signal). The defaults here are that
    schedule compressed to 100 steps (β × 1000 / 100), ``ᾱ_T ≈ 2e-5``.

    Attributes:
        num_steps: DDPM steps, for training and for the reverse chain. Defaults to ``100``.
        beta_start: first β of the linear schedule. Defaults to ``1e-3``.
        beta_end: last β. Defaults to ``0.2``.
        schedule: ``"linear"`` (β from ``beta_start`` to ``beta_end``, ``DiffusionActor``'s) or
            ``"squaredcos"`` (Diffusion Policy's; ``beta_start`` and ``beta_end`` unused), written
            into the actor's schedule buffers, which its chain, :func:`reverse_chain` and
            ``DiffusionBCLoss`` all read (``SCHEDULES``). Defaults to ``"squaredcos"``: sampled, as
            the policy is evaluated, its held-out BC loss on pick (100 demos) is 0.232 at 4 032 steps
            and 0.097 at 16 128, against linear's 0.237 at 4 032 (``results/peer_search/pick/rescored/``).
        hidden_dim: width of the score network. Defaults to ``512``, the held-out BC loss's choice
            among 256 / 512 wide, 3 / 6 blocks and lr 1e-4 / 4e-4 / 1e-3
            (``experiments/peer_search.py``, ``results/peer_search/pick/``).
        num_blocks: residual FiLM blocks. Defaults to ``3``.
        time_embed_dim: size of the sinusoidal step embedding (even). Defaults to ``64``.
        dropout: dropout inside each block. Defaults to ``0.0``.
        sampler: ``"ddpm"``, TorchRL's ``DiffusionActor`` chain over every step, or ``"ddim"``,
            :func:`reverse_chain` over ``inference_steps`` with the clean estimate clipped
            (``SAMPLERS``). Defaults to ``"ddim"``: sampled, TorchRL's unclipped chain diverges (held-out
            BC loss 220 on pick at 1008 steps, DDIM-10 clipped 5.7; ``results/diffusion_sampler/pick/``),
            and it runs 10× fewer score-network calls. ``"ddpm"`` needs ``schedule="linear"``.
        inference_steps: DDIM's steps, evenly spaced over the ``num_steps`` (``ddim`` only).
            Defaults to ``10``.
        eta: DDIM's noise between steps when sampling: ``0`` none, ``1`` DDPM's posterior
            variance (``ddim`` only). Defaults to ``0.0``.
        clip_sample: DDIM's bound on the predicted clean chunk, in standardized action units
            (clamped to ``[-clip_sample, clip_sample]`` at every step, as Diffusion Policy clamps
            to its ``[-1, 1]`` min-max range; without it 10 steps from zeros diverge);
            ``None`` does not clip (``ddim`` only). Defaults to ``4.0``.

    Examples:
        >>> DiffusionConfig().terminal_alpha_bar < 1e-4
        True
        >>> DiffusionConfig(schedule="linear", beta_start=1e-4, beta_end=0.02)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: num_steps=100, beta 0.0001..0.02 end the forward process at alpha_bar=0.364, not in noise ...
        >>> DiffusionConfig(beta_start=0.1, beta_end=0.01)
        Traceback (most recent call last):
        ...
        ValueError: need 0 < beta_start <= beta_end < 1; got beta_start=0.1, beta_end=0.01.
    """

    num_steps: int = 100
    beta_start: float = 1e-3
    beta_end: float = 0.2
    schedule: str = "squaredcos"
    hidden_dim: int = 512
    num_blocks: int = 3
    time_embed_dim: int = 64
    dropout: float = 0.0
    sampler: str = "ddim"
    inference_steps: int = 10
    eta: float = 0.0
    clip_sample: float | None = 4.0

    def __post_init__(self) -> None:
        check_positive(num_steps=self.num_steps, hidden_dim=self.hidden_dim, num_blocks=self.num_blocks,
                       time_embed_dim=self.time_embed_dim, inference_steps=self.inference_steps)
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule={self.schedule!r}: choose one of {list(SCHEDULES)}.")
        if self.sampler not in SAMPLERS:
            raise ValueError(f"sampler={self.sampler!r}: choose one of {list(SAMPLERS)}.")
        if self.schedule == "squaredcos" and self.sampler == "ddpm":
            raise ValueError("schedule='squaredcos' with sampler='ddpm': TorchRL's DDPM step divides by sqrt(alpha_t) "
                             "(0.03 at the last step of this schedule) without clipping and diverges; set sampler=ddim "
                             "(clip_sample keeps its clean estimate bounded), or schedule=linear for TorchRL's chain.")
        if self.inference_steps > self.num_steps:
            raise ValueError(f"inference_steps={self.inference_steps} > num_steps={self.num_steps}: the reverse "
                             f"chain visits a subset of the training steps; set inference_steps <= {self.num_steps}.")
        if not 0.0 <= self.eta <= 1.0:
            raise ValueError(f"eta must be in [0, 1] (0: DDIM, 1: DDPM's variance); got {self.eta}.")
        if self.clip_sample is not None and not self.clip_sample > 0:
            raise ValueError(f"clip_sample must be > 0 standardized units, or none; got {self.clip_sample}.")
        if not 0.0 < self.beta_start <= self.beta_end < 1.0:
            raise ValueError(f"need 0 < beta_start <= beta_end < 1; got beta_start={self.beta_start}, "
                             f"beta_end={self.beta_end}.")
        if self.terminal_alpha_bar > MAX_TERMINAL_ALPHA_BAR:
            raise ValueError(f"num_steps={self.num_steps}, beta {self.beta_start}..{self.beta_end} end the forward "
                             f"process at alpha_bar={self.terminal_alpha_bar:.3g}, not in noise (the reverse chain "
                             f"starts from N(0, I)): raise beta_end or num_steps until it is <= "
                             f"{MAX_TERMINAL_ALPHA_BAR}.")
        if self.time_embed_dim % 2:
            raise ValueError(f"time_embed_dim={self.time_embed_dim} must be even (sin and cos halves).")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1); got {self.dropout}.")

    @property
    def betas(self) -> torch.Tensor:
        """The schedule's β, float64 ``[num_steps]``."""
        if self.schedule == "squaredcos":
            return squared_cosine_betas(self.num_steps)
        return torch.linspace(self.beta_start, self.beta_end, self.num_steps, dtype=torch.float64)

    @property
    def terminal_alpha_bar(self) -> float:
        """``ᾱ_T``: the signal left in the last noised chunk (``sqrt(ᾱ_T)`` of it)."""
        return float(torch.prod(1.0 - self.betas))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields (for checkpoints)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, fields: dict[str, Any]) -> DiffusionConfig:
        """The inverse of :meth:`to_dict`; unknown fields are an error that names them.

        A record from before the sampler and schedule fields ran TorchRL's chain on the linear
        schedule (the defaults then): it reads as ``sampler="ddpm"``, ``schedule="linear"``.
        """
        unknown = sorted(set(fields) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ValueError(f"unknown DiffusionConfig fields {unknown}.")
        return cls(**{**RECORD_DEFAULTS, **fields})


def sampled_steps(num_steps: int, inference_steps: int) -> list[int]:
    """The training steps the reverse chain visits, highest first: ``k * num_steps // inference_steps`` for each ``k``.

    Where ``inference_steps`` divides ``num_steps`` this is the "leading" spacing of diffusers'
    ``DDIMScheduler`` (what Diffusion Policy samples with); otherwise the steps still span the
    whole schedule. The last training step is visited only when every step is: under the squared-cosine
    schedule its ᾱ is capped near 0 (β = 0.999, ᾱ ≈ 2e-7), where the clean estimate divides the
    ε prediction's error by √ᾱ ≈ 5e-4, and a chain that starts there begins from a clipped guess.

    Examples:
        >>> sampled_steps(100, 5)
        [80, 60, 40, 20, 0]
        >>> sampled_steps(100, 10)[:2], sampled_steps(4, 4)
        ([90, 80], [3, 2, 1, 0])
    """
    return [k * num_steps // inference_steps for k in reversed(range(inference_steps))]


def reverse_chain(score_network: nn.Module, alphas_cumprod: torch.Tensor, observation: torch.Tensor, *,
                  sample_dim: int, inference_steps: int, eta: float = 0.0, clip_sample: float | None = None,
                  deterministic: bool = False) -> torch.Tensor:
    """Samples ``[*B, sample_dim]`` given ``observation`` ``[*B, obs_dim]``: DDIM with a clipped clean estimate.

    At each visited step ``t`` (:func:`sampled_steps`) the ε prediction gives the clean sample
    ``x0 = (x_t - sqrt(1 - ᾱ_t) ε) / sqrt(ᾱ_t)``; it is clamped to ``±clip_sample``, ε is
    recomputed from the clamped ``x0``, and the chain moves to the next visited step ``s``:
    ``x_s = sqrt(ᾱ_s) x0 + sqrt(1 - ᾱ_s - σ²) ε + σ z`` with
    ``σ = eta · sqrt((1 - ᾱ_s) / (1 - ᾱ_t) · (1 - ᾱ_t / ᾱ_s))`` (Song et al., 2021). With every
    step and ``eta=1`` this is DDPM's posterior step; the last step returns ``x0``.

    The score network takes ``(x_t ‖ observation ‖ t)`` with the raw step ``t`` as a float, as
    TorchRL's ``DiffusionActor`` and ``DiffusionBCLoss`` feed it.

    Args:
        score_network: the ε predictor (``DiffusionActor.module.score_network``).
        alphas_cumprod: ``ᾱ`` of the training schedule ``[num_steps]``
            (``DiffusionActor.module.alphas_cumprod``).
        observation: the conditioning ``[*B, obs_dim]``.

    Keyword Args:
        sample_dim: size of one sample.
        inference_steps: steps visited, ``1..num_steps``.
        eta: noise between steps, in ``[0, 1]``. Defaults to ``0.0``.
        clip_sample: bound on ``x0``; ``None``: no clipping. Defaults to ``None``.
        deterministic: start from zeros and add no noise (``DiffusionActor``'s deterministic
            interaction type: repeatable, not a sample). Defaults to ``False``.

    Random draws (torch's global RNG): one ``randn`` of ``[*B, sample_dim]`` to start, and one
    per step except the last when ``eta > 0``.

    Examples:
        >>> class Zero(nn.Module):  # predicts no noise: x0 is the scaled input
        ...     def forward(self, x):
        ...         return torch.zeros(*x.shape[:-1], 2)
        >>> alpha_bar = torch.cumprod(1 - torch.linspace(0.1, 0.9, 10), 0)
        >>> x = reverse_chain(Zero(), alpha_bar, torch.zeros(3, 1), sample_dim=2, inference_steps=4, clip_sample=1.5)
        >>> x.shape, bool(x.abs().max() <= 1.5)
        (torch.Size([3, 2]), True)
    """
    batch = observation.shape[:-1]
    dtype = torch.float32 if observation.dtype in (torch.float16, torch.bfloat16) else observation.dtype
    alpha_bar = alphas_cumprod.to(device=observation.device, dtype=dtype)
    steps = sampled_steps(alpha_bar.numel(), inference_steps)
    make = torch.zeros if deterministic else torch.randn
    x = make(*batch, sample_dim, device=observation.device, dtype=dtype)
    for i, t in enumerate(steps):
        step = torch.full((*batch, 1), float(t), device=observation.device, dtype=observation.dtype)
        eps = score_network(torch.cat([x.to(observation.dtype), observation, step], -1)).to(dtype)
        ab_t = alpha_bar[t]
        x0 = (x - (1 - ab_t).sqrt() * eps) / ab_t.sqrt()
        if clip_sample is not None:
            x0 = x0.clamp(-clip_sample, clip_sample)
            eps = (x - ab_t.sqrt() * x0) / (1 - ab_t).sqrt()
        if i == len(steps) - 1:
            return x0.to(observation.dtype)
        ab_s = alpha_bar[steps[i + 1]]
        sigma = 0.0 if deterministic else eta * ((1 - ab_s) / (1 - ab_t) * (1 - ab_t / ab_s)).sqrt()
        x = ab_s.sqrt() * x0 + (1 - ab_s - sigma ** 2).clamp_min(0).sqrt() * eps
        if not deterministic and eta > 0:
            x = x + sigma * torch.randn_like(x)
    raise AssertionError("unreachable: sampled_steps is never empty")


def step_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding ``[…, dim]`` of diffusion steps ``t`` ``[…, 1]`` (as in DDPM).

    Examples:
        >>> step_embedding(torch.zeros(3, 1), 4).tolist()[0]
        [0.0, 0.0, 1.0, 1.0]
    """
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    angles = t.float() * freqs
    return torch.cat([angles.sin(), angles.cos()], -1).to(t.dtype)


class _FiLMBlock(nn.Module):
    """``h + MLP(LayerNorm(h) · (1 + scale) + shift)``, scale and shift from the conditioning."""

    def __init__(self, dim: int, cond_dim: int, dropout: float) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim, elementwise_affine=False)
        self.film = nn.Linear(cond_dim, 2 * dim)
        self.mlp = nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Dropout(dropout), nn.Linear(dim, dim))
        nn.init.zeros_(self.mlp[-1].weight)  # each block starts as the identity: stable early training
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, h: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        scale, shift = self.film(cond).chunk(2, -1)
        return h + self.mlp(self.norm(h) * (1 + scale) + shift)


class ChunkScoreNetwork(nn.Module):
    """The noise predictor ``DiffusionActor`` calls: ``(noisy chunk ‖ observation ‖ t) → ε``.

    ``DiffusionActor`` and ``DiffusionBCLoss`` concatenate the noisy flat chunk ``[…, H·A]``,
    the observation ``[…, obs_dim]`` and the raw step ``t`` ``[…, 1]``; this splits them again,
    embeds ``t`` sinusoidally (a raw integer up to ``num_steps`` is a poor MLP input) and
    conditions residual blocks on (observation, step) with FiLM.

    Keyword Args:
        chunk_dim: ``H·A``.
        obs_dim: the flat observation size.
        hidden_dim: width. Defaults to ``256``.
        num_blocks: residual blocks. Defaults to ``3``.
        time_embed_dim: step-embedding size. Defaults to ``64``.
        dropout: dropout in the blocks. Defaults to ``0.0``.

    Examples:
        >>> net = ChunkScoreNetwork(chunk_dim=10, obs_dim=6, hidden_dim=32, num_blocks=1)
        >>> net(torch.randn(4, 10 + 6 + 1)).shape
        torch.Size([4, 10])
    """

    def __init__(self, *, chunk_dim: int, obs_dim: int, hidden_dim: int = 256, num_blocks: int = 3,
                 time_embed_dim: int = 64, dropout: float = 0.0) -> None:
        super().__init__()
        check_positive(chunk_dim=chunk_dim, obs_dim=obs_dim, hidden_dim=hidden_dim, num_blocks=num_blocks,
                       time_embed_dim=time_embed_dim)
        self.chunk_dim, self.obs_dim, self.time_embed_dim = chunk_dim, obs_dim, time_embed_dim
        self.cond = nn.Sequential(nn.Linear(obs_dim + time_embed_dim, hidden_dim), nn.SiLU(),
                                  nn.Linear(hidden_dim, hidden_dim))
        self.inp = nn.Linear(chunk_dim, hidden_dim)
        self.blocks = nn.ModuleList(_FiLMBlock(hidden_dim, hidden_dim, dropout) for _ in range(num_blocks))
        self.out = nn.Sequential(nn.LayerNorm(hidden_dim), nn.Linear(hidden_dim, chunk_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-1] != self.chunk_dim + self.obs_dim + 1:
            raise ValueError(f"score-network input of size {x.shape[-1]}: expected chunk {self.chunk_dim} + "
                             f"observation {self.obs_dim} + step 1.")
        noisy, observation, t = x.split([self.chunk_dim, self.obs_dim, 1], -1)
        cond = self.cond(torch.cat([observation, step_embedding(t, self.time_embed_dim)], -1))
        h = self.inp(noisy)
        for block in self.blocks:
            h = block(h, cond)
        return self.out(h)


class DiffusionChunkNet(nn.Module):
    """The diffusion policy as a plain module: RPT's current-step inputs → absolute action chunk.

    ``inputs`` (ours) standardizes and flattens the latents and state; ``diffusion`` is TorchRL's
    :class:`~torchrl.modules.DiffusionActor` over the flat standardized chunk ``H·A`` with a
    :class:`ChunkScoreNetwork`. A forward pass runs its chain (``sampler="ddpm"``) or
    :func:`reverse_chain` on its schedule and score network (``"ddim"``).

    Noise: sampling draws from torch's global RNG: the same seed (``torch.manual_seed``),
    inputs and batch give the same chunk; each call otherwise samples a new one. Under
    :func:`tensordict.nn.set_interaction_type` ``("deterministic")`` the chain starts from zeros
    and adds no noise (repeatable without seeding, but not a sample; evaluation samples:
    :attr:`DiffusionChunkActor.default_exploration`).

    Args:
        config: the hyper-parameters. Defaults to ``None`` (:class:`DiffusionConfig`'s).

    Keyword Args:
        latent_dim: one camera latent's size.
        n_cams: cameras per step.
        state_dim: state size. Defaults to ``8``.
        action_dim: action size. Defaults to ``8``.
        chunk_size: actions per prediction ``H``. Defaults to ``16`` (RPT's).

    Examples:
        >>> net = DiffusionChunkNet(DiffusionConfig(num_steps=10, beta_end=0.8, hidden_dim=16, num_blocks=1),
        ...                         latent_dim=4, n_cams=3, chunk_size=5)
        >>> latent, state = torch.randn(2, 1, 3, 4), torch.randn(2, 1, 8)
        >>> _ = torch.manual_seed(0); a = net(latent, state)
        >>> _ = torch.manual_seed(0); b = net(latent, state)
        >>> a.shape, torch.equal(a, b)
        (torch.Size([2, 5, 8]), True)
    """

    def __init__(self, config: DiffusionConfig | None = None, *, latent_dim: int, n_cams: int,
                 state_dim: int = STATE_DIM, action_dim: int = ACTION_DIM, chunk_size: int = 16) -> None:
        super().__init__()
        check_positive(chunk_size=chunk_size)
        self.config = config or DiffusionConfig()
        self.chunk_size = chunk_size
        self.inputs = PeerInputs(latent_dim=latent_dim, n_cams=n_cams, state_dim=state_dim, action_dim=action_dim)
        c = self.config
        score = ChunkScoreNetwork(chunk_dim=chunk_size * action_dim, obs_dim=self.inputs.obs_dim,
                                  hidden_dim=c.hidden_dim, num_blocks=c.num_blocks, time_embed_dim=c.time_embed_dim,
                                  dropout=c.dropout)
        self.diffusion = DiffusionActor(action_dim=chunk_size * action_dim, score_network=score,
                                        num_steps=c.num_steps, beta_start=c.beta_start, beta_end=c.beta_end)
        if c.schedule != "linear":  # DiffusionActor builds linear β only; every user reads these buffers
            ddpm, betas = self.diffusion.module, c.betas
            ddpm.betas.copy_(betas)
            ddpm.alphas.copy_(1 - betas)
            ddpm.alphas_cumprod.copy_(torch.cumprod(1 - betas, dim=0))

    def forward(self, latent: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """A sampled absolute chunk ``[*B, H, A]`` from windows ``[*B, T, n_cams, D]``, ``[*B, T, S]``."""
        observation = self.inputs(latent, state)
        c, ddpm = self.config, self.diffusion.module
        if c.sampler == "ddpm":
            flat = self.diffusion(TensorDict({"observation": observation}, observation.shape[:-1])).get("action")
        else:
            flat = reverse_chain(ddpm.score_network, ddpm.alphas_cumprod, observation, sample_dim=ddpm.action_dim,
                                 inference_steps=c.inference_steps, eta=c.eta, clip_sample=c.clip_sample,
                                 deterministic=interaction_type() == InteractionType.DETERMINISTIC)
        return self.inputs.denormalize_actions(flat.unflatten(-1, (self.chunk_size, self.inputs.action_dim)))


class DiffusionChunkActor(PeerChunkActor):
    """The TensorDict actor of :class:`DiffusionChunkNet`: reads RPT's context, writes RPT's chunk.

    Reads the windows at ``latent_key`` and ``state_key`` (their last step) and writes a
    sampled absolute chunk at ``chunk_key`` ``[*B, H, A]``, so it runs under
    :func:`~rpt_torchrl.policy.make_policy`. Sampling draws from torch's global RNG (see
    :class:`DiffusionChunkNet`): seed torch for a repeatable rollout. Under
    ``MultiStepActorWrapper`` only the envs that re-plan are queried, so a seeded batched
    rollout is repeatable as a whole, not env by env.

    Args:
        net: the module to run.

    Keyword Args:
        latent_key: the latent window. Defaults to ``("context", "latent")``.
        state_key: the state window. Defaults to ``("context", "state")``.
        chunk_key: where the chunk is written. Defaults to ``("vla_action", "chunk")``.

    Examples:
        >>> net = DiffusionChunkNet(DiffusionConfig(num_steps=10, beta_end=0.8, hidden_dim=16, num_blocks=1),
        ...                         latent_dim=4, n_cams=3, chunk_size=5)
        >>> td = TensorDict({"context": {"latent": torch.randn(2, 4, 3, 4), "state": torch.randn(2, 4, 8)}}, [2])
        >>> DiffusionChunkActor(net)(td)["vla_action", "chunk"].shape
        torch.Size([2, 5, 8])
    """

    method = "diffusion"
    default_exploration = "random"
    """Executed and scored sampling (:func:`~rpt_torchrl.evaluate.policy_exploration`), as Diffusion Policy
    runs: the chain from zeros (TorchRL's ``DETERMINISTIC``) ends off the data once the score network
    is trained (pick, 100 demos, 16 128 steps: held-out chunk error 0.244 from zeros, 0.097 sampled)."""

    def __init__(self, net: DiffusionChunkNet, *, latent_key: NestedKey = CONTEXT_LATENT_KEY,
                 state_key: NestedKey = CONTEXT_STATE_KEY, chunk_key: NestedKey = CHUNK_KEY) -> None:
        super().__init__(net, latent_key=latent_key, state_key=state_key, chunk_key=chunk_key)

    @property
    def config(self) -> DiffusionConfig:
        return self.net.config


class DiffusionChunkLoss(PeerChunkLoss):
    """TorchRL's :class:`~torchrl.objectives.DiffusionBCLoss` on RPT's fine-tuning batches.

    Consumes the batches of :func:`~rpt_torchrl.train.windows.context_windows` as they are:
    the context windows, the absolute target chunk ``("vla_action", "chunk")`` ``[*B, H, A]``
    and ``action_is_pad`` ``[*B, H]``. Targets are standardized with the actor's action
    statistics and flattened; ``DiffusionBCLoss`` noises them at a random step and scores the
    ε-prediction of the actor's own score network (parameters shared, not copied).

    Padding: ``DiffusionBCLoss`` takes no mask, so it runs with ``reduction="none"`` and the
    per-entry squared errors of padded steps are left out of the mean (sum over valid entries /
    their count, as TorchRL's ``BCLoss`` with ``pad_mask``). Padded steps are also replaced by
    the last valid action before noising (what ``ActionChunkTransform`` writes there anyway),
    since the score network sees the whole noisy chunk: what a padded step holds cannot change
    the loss.

    Output: ``"loss_diffusion_bc"``, the objective (the only entry). The input is never
    written to. The step ``t`` and the noise come from torch's global RNG.

    Args:
        actor: the :class:`DiffusionChunkActor` to train.

    Examples:
        >>> from rpt_torchrl.peers import unit_statistics
        >>> net = DiffusionChunkNet(DiffusionConfig(num_steps=10, beta_end=0.8, hidden_dim=16, num_blocks=1),
        ...                         latent_dim=4, n_cams=3, chunk_size=5)
        >>> net.inputs.set_statistics(unit_statistics(latent_dim=4))
        >>> loss = DiffusionChunkLoss(DiffusionChunkActor(net))
        >>> batch = TensorDict({"context": {"latent": torch.randn(2, 1, 3, 4), "state": torch.randn(2, 1, 8)},
        ...                     "vla_action": {"chunk": torch.randn(2, 5, 8)},
        ...                     "action_is_pad": torch.zeros(2, 5, dtype=torch.bool)}, [2])
        >>> loss(batch)["loss_diffusion_bc"].backward()
    """

    def __init__(self, actor: DiffusionChunkActor) -> None:
        super().__init__(actor)
        self.bc_loss = DiffusionBCLoss(actor.net.diffusion, reduction="none")

    @property
    def out_keys(self) -> list[str]:
        return ["loss_diffusion_bc"]

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        observation, target, is_pad = self.standardized_batch(tensordict)
        batch = observation.shape[:-1]
        inner = TensorDict({"observation": observation, "action": target.flatten(-2)}, batch)
        per_entry = self.bc_loss(inner)["loss_diffusion_bc"]  # [*B, H·A]
        valid = (~is_pad).unsqueeze(-1).expand(target.shape).flatten(-2)
        loss = self._reduce_loss(per_entry, mask=valid, reduction="mean")
        return TensorDict({"loss_diffusion_bc": loss}, [])
