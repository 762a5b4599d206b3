"""The one check that something on disk was made with the settings a command asks for.

Datasets, encodings, training runs, pipeline stages and experiment points each record the
settings that make them what they are (their *identity*). Before a command reuses, resumes or
appends to one, it compares the recorded identity with its own through :func:`check_identity`,
which names every field that differs and says what to do.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from typing import Any

__all__ = ["SettingsMismatchError", "check_identity", "differing_fields", "same_identity"]


class SettingsMismatchError(ValueError):
    """Something on disk was made with other settings than the ones asked for; the message names them."""


def _canonical(value: Any) -> Any:
    # Through JSON, so a tuple equals the list it was saved as and 1 equals 1.0 as on disk.
    return json.loads(json.dumps(value, sort_keys=True, default=str))


def differing_fields(recorded: Mapping[str, Any], wanted: Mapping[str, Any], *,
                     fields: Iterable[str] | None = None) -> list[str]:
    """The sorted names whose values differ (a field missing on one side differs).

    Keyword Args:
        fields: compare only these names. Defaults to ``None`` (every name on either side).

    Examples:
        >>> differing_fields({"task": "pick", "seed": 0}, {"task": "pick", "seed": 1})
        ['seed']
        >>> differing_fields({"cameras": ("hand",)}, {"cameras": ["hand"]})
        []
    """
    names = set(recorded) | set(wanted) if fields is None else set(fields)
    return sorted(n for n in names if _canonical(recorded.get(n)) != _canonical(wanted.get(n)))


def same_identity(recorded: Mapping[str, Any], wanted: Mapping[str, Any], *,
                  fields: Iterable[str] | None = None) -> bool:
    """Whether :func:`differing_fields` finds nothing."""
    return not differing_fields(recorded, wanted, fields=fields)


def check_identity(recorded: Mapping[str, Any], wanted: Mapping[str, Any], *, where: Any,
                   fix: str = "use another --out, or the settings it was made with",
                   fields: Iterable[str] | None = None, error: type[ValueError] = SettingsMismatchError) -> None:
    """Raises ``error`` naming each differing field with both values, unless the identities match.

    Keyword Args:
        where: the path (or name) of what was recorded, for the message.
        fix: what the user should do, for the message.
        fields: compare only these names. Defaults to ``None`` (every name on either side).
        error: the exception class raised. Defaults to :class:`SettingsMismatchError`.

    Examples:
        >>> check_identity({"seed": 0}, {"seed": 0}, where="runs/a")
        >>> check_identity({"seed": 0}, {"seed": 1}, where="runs/a")
        Traceback (most recent call last):
        ...
        rpt_torchrl.identity.SettingsMismatchError: runs/a was made with other settings (seed: recorded 0, asked 1): use another --out, or the settings it was made with.
    """
    differ = differing_fields(recorded, wanted, fields=fields)
    if differ:
        shown = "; ".join(f"{n}: recorded {_short(recorded.get(n))}, asked {_short(wanted.get(n))}" for n in differ)
        raise error(f"{where} was made with other settings ({shown}): {fix}.")


def _short(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."
