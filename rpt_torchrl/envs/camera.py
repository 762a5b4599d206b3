"""A camera observable that keeps its ``engine.Camera`` between frames.

``observable.MJCFCamera`` renders through ``physics.render``, which builds a new
``dm_control.mujoco.engine.Camera`` (a new ``MjvScene``, sized for the model's geoms) for every
frame and frees it again: at 64 px that is ~5 ms of a ~14 ms frame on a CPU. The scene holds
no state between frames (``Camera.render`` rebuilds its geoms, lights and camera pose from
``physics.data`` with ``mjv_updateScene`` each time), so one camera built once renders the same
pixels.
"""

from __future__ import annotations

import numpy as np
from dm_control.composer.observation import observable
from dm_control.mujoco import engine


class CachedMJCFCamera(observable.MJCFCamera):
    """:class:`~dm_control.composer.observation.observable.MJCFCamera` that reuses one camera.

    The ``engine.Camera`` is built on the first frame and kept while the physics, its compiled
    model, its rendering contexts and the image size stay the same; any change (composer
    recompiles the physics at the first reset and whenever the MJCF changes) builds a new one.
    Frames are bit-identical to ``MJCFCamera``'s and are returned as copies, because the
    camera's pixel buffer is overwritten by the next frame.

    Args:
        mjcf_element: a ``<camera>`` ``mjcf.Element``.
        **kwargs: as for ``MJCFCamera`` (``height``, ``width``, ``depth``, ...).
    """

    def __init__(self, mjcf_element, **kwargs) -> None:
        super().__init__(mjcf_element, **kwargs)
        self._camera: engine.Camera | None = None
        self._camera_key: tuple = ()

    def _camera_for(self, physics) -> engine.Camera:
        """The cached camera for ``physics``, rebuilt when what it was built for has changed."""
        # Held objects compared with ``is``: unlike ids, they cannot be recycled while cached.
        # physics is composer's weakref proxy, a new object for every compiled Physics; the data
        # and contexts change when a Physics is reloaded in place or its GL context is remade.
        key = (physics, physics.data, physics.contexts, self._height, self._width)
        cached = self._camera_key
        if self._camera is None or len(cached) != len(key) or any(a is not b for a, b in zip(cached, key)):
            self._camera = engine.Camera(
                physics, height=self._height, width=self._width,
                camera_id=self._mjcf_element.full_identifier,
            )
            self._camera_key = key
        return self._camera

    def _callable(self, physics):
        def get_observation() -> np.ndarray:
            pixels = self._camera_for(physics).render(
                depth=self._depth,
                segmentation=self._segmentation,
                scene_option=self._scene_option,
                render_flag_overrides=self._render_flag_overrides,
            )
            # A view of the camera's buffer: copy it before the next frame overwrites it.
            return np.array(np.atleast_3d(pixels))

        return get_observation

    def __getstate__(self) -> dict:
        # A camera holds native scene and GL handles: never pickled, rebuilt on first use.
        state = self.__dict__.copy()
        state["_camera"], state["_camera_key"] = None, ()
        return state
