"""Choosing which parts of a sensorimotor Transformer train: full, partial, or linear probe."""

from __future__ import annotations

from torch import nn

from rpt_torchrl.models.sensorimotor import SensorimotorTransformer

Trainable = str | int


def set_trainable(net: SensorimotorTransformer, trainable: Trainable, *, heads: nn.Module | None = None) -> list[str]:
    """Freezes ``net`` except what ``trainable`` names; returns the names of the trainable parameters.

    Args:
        net: the sensorimotor Transformer (pre-trained or fresh).
        trainable: ``"all"`` (full fine-tuning: tokenizer, trunk, heads), ``"head"``/``0``
            (linear probe: nothing in ``net``, only ``heads``), or ``k`` >= 1 (the last ``k`` trunk
            blocks and the trunk's final norm; ``k = num_blocks`` trains the whole trunk with
            the tokenizer frozen).

    Keyword Args:
        heads: a read-out outside ``net`` (e.g. the actor's chunk head); always trainable.

    Examples:
        >>> from rpt_torchrl.models import RPTConfig, SensorimotorTransformer
        >>> net = SensorimotorTransformer(RPTConfig(latent_dim=8, hidden_dim=16, num_heads=2, num_blocks=3))
        >>> names = set_trainable(net, 1)
        >>> sorted({n.split(".")[3] for n in names if n.startswith("net.trunk.blocks")})
        ['2']
    """
    if trainable == "head":
        trainable = 0
    if trainable != "all" and not (isinstance(trainable, int) and 0 <= trainable <= net.config.num_blocks):
        raise ValueError(f"trainable={trainable!r}: use 'all', 'head', or an int k in [0, "
                         f"{net.config.num_blocks}] (the number of last blocks to train).")
    for param in net.parameters():
        param.requires_grad_(trainable == "all")
    if isinstance(trainable, int) and trainable > 0:
        for block in net.trunk.blocks[len(net.trunk.blocks) - trainable:]:
            block.requires_grad_(True)
        net.trunk.norm.requires_grad_(True)
    if heads is not None:
        heads.requires_grad_(True)
    names = [f"net.{n}" for n, p in net.named_parameters() if p.requires_grad]
    if heads is not None:
        names += [f"head.{n}" for n, p in heads.named_parameters()]
    return names


def parse_trainable(text: str) -> Trainable:
    """``"all"``, ``"head"`` or an int, from a command line."""
    text = text.strip()
    if text in ("all", "head"):
        return text
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"--trainable {text!r}: use all, head, or a number of blocks.") from None
