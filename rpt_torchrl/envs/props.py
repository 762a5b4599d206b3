"""Objects on the table: single-geom free props and the static bin."""

from __future__ import annotations

import numpy as np
from dm_control import composer, mjcf

SOFT_SOLREF = (0.03, 0.6)
SOFT_SOLIMP = (0.5, 0.95, 0.01)
"""A compliant rigid primitive: the cheap stand-in for a soft object (flexcomp costs ~7x)."""


class Prop(composer.Entity):
    """A free single-geom object (box, cylinder, sphere, capsule).

    Args:
        shape: MuJoCo geom type.
        size: MuJoCo ``size`` of that geom type (half-extents for a box).
        soft: make contacts compliant (a sponge-like object).
        condim: MuJoCo contact dimensionality (6 adds rolling friction).
    """

    def _build(
        self,
        name: str,
        *,
        shape: str = "box",
        size=(0.025, 0.025, 0.025),
        mass: float = 0.1,
        rgba=(0.8, 0.2, 0.2, 1.0),
        soft: bool = False,
        condim: int = 4,
    ) -> None:
        self._mjcf_root = mjcf.RootElement(model=name)
        extra = {"solref": SOFT_SOLREF, "solimp": SOFT_SOLIMP} if soft else {}
        self._geom = self._mjcf_root.worldbody.add(
            "geom",
            name="geom",
            type=shape,
            size=size,
            mass=mass,
            rgba=rgba,
            friction=(1.0, 0.005, 0.002),
            condim=condim,
            **extra,
        )
        self.shape = shape
        self.soft = soft
        self.half_extents = _half_extents(shape, np.asarray(size, dtype=np.float64))

    @property
    def mjcf_model(self):
        return self._mjcf_root

    @property
    def geom(self):
        return self._geom


def _half_extents(shape: str, size: np.ndarray) -> np.ndarray:
    """Half-extents of the geom's bounding box in its own frame."""
    if shape == "box":
        return size[:3].copy()
    if shape == "sphere":
        return np.repeat(size[0], 3)
    if shape == "cylinder":
        return np.array([size[0], size[0], size[1]])
    if shape == "capsule":
        return np.array([size[0], size[0], size[1] + size[0]])
    raise ValueError(f"shape={shape!r} is not one of 'box', 'sphere', 'cylinder', 'capsule'.")


class Bin(composer.Entity):
    """An open box made of five static boxes; ``size`` is outer (x, y, height) in metres."""

    def _build(self, name: str = "bin", *, size=(0.30, 0.40, 0.08), wall: float = 0.01) -> None:
        self._mjcf_root = mjcf.RootElement(model=name)
        hx, hy, h = size[0] / 2, size[1] / 2, size[2]
        rgba = (0.45, 0.35, 0.25, 1.0)
        body = self._mjcf_root.worldbody
        body.add("geom", name="floor", type="box", size=(hx, hy, wall / 2), pos=(0, 0, wall / 2), rgba=rgba)
        for side, sign in (("px", 1), ("nx", -1)):
            body.add("geom", name=f"wall_{side}", type="box", size=(wall / 2, hy, h / 2),
                     pos=(sign * (hx - wall / 2), 0, h / 2), rgba=rgba)
        for side, sign in (("py", 1), ("ny", -1)):
            body.add("geom", name=f"wall_{side}", type="box", size=(hx, wall / 2, h / 2),
                     pos=(0, sign * (hy - wall / 2), h / 2), rgba=rgba)
        self.height = h
        self.inner_half_extents = np.array([hx - wall, hy - wall])
        self.floor_height = wall

    @property
    def mjcf_model(self):
        return self._mjcf_root
