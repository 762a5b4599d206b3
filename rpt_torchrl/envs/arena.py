"""The table scene: a table-top plane at z = 0, shadow-free lights and the two side cameras."""

from __future__ import annotations

import numpy as np
from dm_control import composer, mjcf

SIDE_CAMERAS = {
    "left": ((0.95, 0.5, 0.55), (0.52, 0.0, 0.03)),
    "right": ((0.95, -0.5, 0.55), (0.52, 0.0, 0.03)),
}
"""Camera name -> (position, point looked at), in metres: in front of the table, left and right
of the robot, both aimed at the workspace centre, so the arm reaches toward them and never
hides the objects. Framed on the workspace: at 64 px a 5 cm cube is 4.2-6.3 px across (median 5;
it was 2.6-3.7 px from the earlier side views at y = +-0.85, whose upper half was wall and sky)."""
SIDE_CAMERA_FOVY = 42.0


def look_at_xyaxes(position, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """MuJoCo camera ``xyaxes`` for a camera at ``position`` looking at ``target``.

    MuJoCo cameras look along their -z axis with +y up in the image.
    """
    forward = np.asarray(target, float) - np.asarray(position, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    image_up = np.cross(right, forward)
    return np.concatenate([right, image_up])


class TableArena(composer.Arena):
    """Table top (the z = 0 plane) with the robot's base at the origin."""

    def _build(self, name: str = "table", *, render_size: int = 640) -> None:
        super()._build(name=name)
        root = self._mjcf_root
        # Offscreen buffer must hold the largest image we render.
        global_ = getattr(root.visual, "global")
        global_.offwidth = max(render_size, 640)
        global_.offheight = max(render_size, 480)
        root.visual.quality.shadowsize = 0
        root.visual.headlight.ambient = (0.35, 0.35, 0.35)
        root.visual.headlight.diffuse = (0.4, 0.4, 0.4)
        root.option.integrator = "implicitfast"
        root.option.cone = "elliptic"
        root.option.impratio = 10
        root.option.timestep = 0.002
        root.asset.add(
            "texture", name="sky", type="skybox", builtin="gradient",
            rgb1=(0.75, 0.8, 0.85), rgb2=(0.3, 0.35, 0.4), width=64, height=64,
        )
        tex = root.asset.add(
            "texture", name="table_tex", type="2d", builtin="checker",
            rgb1=(0.62, 0.55, 0.45), rgb2=(0.58, 0.51, 0.42), width=256, height=256,
        )
        mat = root.asset.add("material", name="table_mat", texture=tex, texrepeat=(8, 8))
        self._table = root.worldbody.add(
            "geom", name="table", type="plane", size=(1.2, 1.2, 0.05), material=mat,
            friction=(1.0, 0.005, 0.0001), condim=4,
        )
        for i, pos in enumerate(((0.5, 0.8, 1.5), (0.5, -0.8, 1.5))):
            root.worldbody.add(
                "light", name=f"light{i}", pos=pos, dir=-np.asarray(pos) / np.linalg.norm(pos),
                directional=False, castshadow=False, diffuse=(0.5, 0.5, 0.5),
            )
        self._cameras = {}
        for cam, (pos, target) in SIDE_CAMERAS.items():
            self._cameras[cam] = root.worldbody.add(
                "camera", name=f"{cam}_camera", pos=pos,
                xyaxes=look_at_xyaxes(pos, target), fovy=SIDE_CAMERA_FOVY,
            )

    @property
    def table(self):
        return self._table

    @property
    def cameras(self) -> dict:
        """``left`` and ``right`` world cameras (MJCF elements)."""
        return self._cameras
