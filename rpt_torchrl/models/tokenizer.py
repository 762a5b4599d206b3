"""``SensorimotorTokenizer``: latents, states and actions → interleaved tokens ``[B, T·M, D]``."""

from __future__ import annotations

import torch
from torch import nn

from rpt_torchrl.models.config import RPTConfig
from rpt_torchrl.models.normalization import Standardizer


class SensorimotorTokenizer(nn.Module):
    """One linear encoder per modality, a mask token per modality, a positional embedding per step.

    Per timestep the tokens are ``[cam_1 … cam_C, state, action]`` (the paper's order), so token
    ``t·M + m`` is modality ``m`` at step ``t``. All tokens of a step share that step's
    positional embedding; there is no modality embedding (each modality has its own encoder).
    A masked token is replaced by its modality's learned mask token (shared across time) before
    the positional embedding is added. Inputs are standardized with the dataset's statistics
    (held in :class:`~rpt_torchrl.models.normalization.Standardizer` buffers).

    Args:
        config: the model configuration (``latent_dim`` must be set).

    Examples:
        >>> cfg = RPTConfig(latent_dim=32, hidden_dim=16, num_heads=2, context_length=4)
        >>> tok = SensorimotorTokenizer(cfg)
        >>> tokens = tok(torch.zeros(2, 4, 3, 32), torch.zeros(2, 4, 8), torch.zeros(2, 4, 8))
        >>> tokens.shape  # [B, T * M, D] with M = 3 cameras + state + action
        torch.Size([2, 20, 16])
    """

    def __init__(self, config: RPTConfig) -> None:
        super().__init__()
        if config.latent_dim is None:
            raise ValueError("RPTConfig.latent_dim is None: set it to the vision encoder's embed_dim "
                             "(an encoded dataset's meta.json has it as 'latent_dim').")
        self.config = config
        dim = config.hidden_dim
        self.latent_norm = Standardizer(config.latent_dim)
        self.state_norm = Standardizer(config.state_dim)
        self.action_norm = Standardizer(config.action_dim)
        self.encoders = nn.ModuleDict({cam: nn.Linear(config.latent_dim, dim) for cam in config.cameras})
        self.encoders["state"] = nn.Linear(config.state_dim, dim)
        self.encoders["action"] = nn.Linear(config.action_dim, dim)
        self.mask_token = nn.Parameter(torch.zeros(config.num_modalities, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, config.context_length, 1, dim))
        nn.init.trunc_normal_(self.mask_token, std=config.init_std)
        nn.init.trunc_normal_(self.pos_embed, std=config.init_std)

    def normalize(self, latent: torch.Tensor, state: torch.Tensor, action: torch.Tensor) -> list[torch.Tensor]:
        """The standardized inputs, one ``[B, T, dim_m]`` tensor per modality (the targets)."""
        if self.config.standardize_latents:
            latent = self.latent_norm(latent)
        return [*latent.unbind(-2), self.state_norm(state), self.action_norm(action)]

    def embed(self, inputs: list[torch.Tensor], mask: torch.Tensor | None = None) -> torch.Tensor:
        """Encodes standardized inputs (from :meth:`normalize`) to tokens ``[B, T·M, D]``."""
        tokens = torch.stack(
            [encoder(x) for encoder, x in zip(self.encoders.values(), inputs)], dim=-2
        )  # [B, T, M, D]
        batch, steps, modalities, dim = tokens.shape
        if steps > self.config.context_length:
            raise ValueError(
                f"a window of {steps} steps is longer than context_length={self.config.context_length}: "
                "sample shorter windows or build the model with a longer context."
            )
        if mask is not None:
            tokens = torch.where(mask[..., None], self.mask_token.to(tokens.dtype), tokens)
        tokens = tokens + self.pos_embed[:, :steps]
        return tokens.reshape(batch, steps * modalities, dim)

    def forward(self, latent: torch.Tensor, state: torch.Tensor, action: torch.Tensor,
                mask: torch.Tensor | None = None) -> torch.Tensor:
        """Tokens ``[B, T·M, D]`` from latents ``[B, T, C, L]``, states and actions ``[B, T, 8]``."""
        if latent.shape[-2] != len(self.config.cameras):
            raise ValueError(
                f"latents have {latent.shape[-2]} cameras, the model expects {len(self.config.cameras)} "
                f"{self.config.cameras}: encode the dataset with the same cameras."
            )
        return self.embed(self.normalize(latent, state, action), mask)
