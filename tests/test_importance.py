"""Permutation importance of a fine-tuned actor's inputs."""

import pytest
import torch
from tensordict import TensorDict

from rpt_torchrl.models import ActionChunkActor, RPTConfig
from rpt_torchrl.train.finetune import bc_loss
from rpt_torchrl.train.importance import permutation_importance
from rpt_torchrl.train.windows import context_windows

CFG = RPTConfig(latent_dim=6, hidden_dim=16, num_heads=2, num_blocks=1, context_length=3)


def windows(n=40):
    g = torch.Generator().manual_seed(0)
    data = TensorDict({("observation", "latent"): torch.randn(n, 3, 6, generator=g),
                       ("observation", "state"): torch.randn(n, 8, generator=g),
                       "action": torch.randn(n, 8, generator=g), "episode": torch.arange(n) // 10}, [n])
    return context_windows(data, torch.arange(n), context=3, chunk=2)


def test_an_unread_camera_leaves_the_loss_unchanged_and_a_read_one_does_not():
    torch.manual_seed(0)
    actor = ActionChunkActor(CFG, chunk_size=2).eval()
    with torch.no_grad():
        for param in actor.parameters():  # weights large enough that every read input moves the loss
            param.normal_(0.0, 0.3)
        actor.net.tokenizer.encoders["left"].weight.zero_()  # the left camera's token ignores its latent
    figures = permutation_importance(bc_loss(actor), windows(), cameras=CFG.cameras, batch_size=7)
    assert figures["camera left"] == pytest.approx(figures["intact"], rel=1e-6)
    for name in ("camera hand", "camera right", "all cameras", "state", "past actions"):
        assert figures[name] != pytest.approx(figures["intact"], rel=1e-5), name


def test_intact_is_the_plain_validation_loss():
    actor = ActionChunkActor(CFG, chunk_size=2).eval()
    w = windows()
    with torch.no_grad():
        expected = float(bc_loss(actor)(w.clone())["loss_bc"])
    assert permutation_importance(bc_loss(actor), w, cameras=CFG.cameras)["intact"] == pytest.approx(expected, rel=1e-5)


def test_bad_input_is_explained():
    actor = ActionChunkActor(CFG, chunk_size=2)
    with pytest.raises(ValueError, match="cameras names 2 cameras"):
        permutation_importance(bc_loss(actor), windows(), cameras=["hand", "left"])
    with pytest.raises(ValueError, match="at least 2"):
        permutation_importance(bc_loss(actor), windows()[:1], cameras=CFG.cameras)
