"""Cameras that keep their ``engine.Camera`` between frames.

``observable.MJCFCamera`` renders through ``physics.render``, which builds a new
``dm_control.mujoco.engine.Camera`` (a new ``MjvScene``, sized for the model's geoms) for every
frame and frees it again: at 64 px that is ~5 ms of a ~14 ms frame on a CPU. The scene holds
no state between frames (``Camera.render`` rebuilds its geoms, lights and camera pose from
``physics.data`` with ``mjv_updateScene`` each time), so one camera built once renders the same
pixels.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from dm_control.composer.observation import observable
from dm_control.mujoco import engine


class CameraCache:
    """One ``engine.Camera`` for one view, kept while what it was built for stays the same.

    The camera is built on the first frame and rebuilt when the physics, its data, its rendering
    contexts or the image size change (composer recompiles the physics at the first reset and
    whenever the MJCF changes; a ``dm_control.suite`` physics keeps one for its whole life).
    Frames are bit-identical to ``physics.render``'s and are returned as copies, because the
    camera's pixel buffer is overwritten by the next frame. :class:`CachedMJCFCamera` (composer
    tasks) and the ALOHA tasks (:mod:`rpt_torchrl.envs.aloha`) render through it.

    Examples:
        >>> from dm_control import mujoco
        >>> physics = mujoco.Physics.from_xml_string(
        ...     '<mujoco><worldbody><camera name="c" pos="0 0 1"/><geom size=".1"/></worldbody></mujoco>')
        >>> cache = CameraCache()
        >>> frame = cache.render(physics, camera_id="c", height=32, width=48)
        >>> frame.shape, cache.camera(physics, camera_id="c", height=32, width=48) is cache.camera(
        ...     physics, camera_id="c", height=32, width=48)
        ((32, 48, 3), True)
    """

    def __init__(self) -> None:
        self._camera: engine.Camera | None = None
        self._key: tuple = ()

    def camera(self, physics, *, camera_id, height: int, width: int) -> engine.Camera:
        """The cached camera for ``physics``, rebuilt when what it was built for has changed.

        ``camera_id`` (a name or index) may be a callable returning one: it is then called only
        when a camera is built.
        """
        # Held objects compared with ``is``: unlike ids, they cannot be recycled while cached.
        # physics is composer's weakref proxy, a new object for every compiled Physics; the data
        # and contexts change when a Physics is reloaded in place or its GL context is remade.
        key = (physics, physics.data, physics.contexts, height, width)
        cached = self._key
        if self._camera is None or len(cached) != len(key) or any(a is not b for a, b in zip(cached, key)):
            self._camera = engine.Camera(
                physics, height=height, width=width, camera_id=camera_id() if callable(camera_id) else camera_id,
            )
            self._key = key
        return self._camera

    def render(self, physics, *, camera_id, height: int, width: int, **render_kwargs) -> np.ndarray:
        """One frame ``[H, W, 3]`` (a copy), rendered by the cached camera; ``render_kwargs`` go to
        ``engine.Camera.render`` (``depth``, ``segmentation``, ``scene_option``, ...)."""
        pixels = self.camera(physics, camera_id=camera_id, height=height, width=width).render(**render_kwargs)
        # A view of the camera's buffer: copy it before the next frame overwrites it.
        return np.array(np.atleast_3d(pixels))

    def __getstate__(self) -> dict:
        # A camera holds native scene and GL handles: never pickled, rebuilt on first use.
        return {"_camera": None, "_key": ()}


class CachedMJCFCamera(observable.MJCFCamera):
    """:class:`~dm_control.composer.observation.observable.MJCFCamera` that reuses one camera.

    Renders through a :class:`CameraCache`: the ``engine.Camera`` is built on the first frame and
    kept while the physics, its compiled model, its rendering contexts and the image size stay
    the same. Frames are bit-identical to ``MJCFCamera``'s.

    Args:
        mjcf_element: a ``<camera>`` ``mjcf.Element``.

    Keyword Args:
        renders: called at each frame; when it answers ``False`` the frame is not rendered and
            zeros of its shape are returned instead (a task with a
            :class:`~rpt_torchrl.envs.frames.FrameSchedule`: a frame no query reads).
            Defaults to ``None`` (every frame is rendered).
        **kwargs: as for ``MJCFCamera`` (``height``, ``width``, ``depth``, ...).
    """

    def __init__(self, mjcf_element, *, renders: Callable[[], bool] | None = None, **kwargs) -> None:
        super().__init__(mjcf_element, **kwargs)
        self._cache = CameraCache()
        self._renders = renders

    def _camera_for(self, physics) -> engine.Camera:
        """The cached camera for ``physics``, rebuilt when what it was built for has changed."""
        return self._cache.camera(physics, camera_id=lambda: self._mjcf_element.full_identifier,
                                  height=self._height, width=self._width)

    def _callable(self, physics):
        def get_observation() -> np.ndarray:
            if self._renders is not None and not self._renders():
                return np.zeros(self.array_spec.shape, self.array_spec.dtype)
            return self._cache.render(
                physics, camera_id=lambda: self._mjcf_element.full_identifier, height=self._height,
                width=self._width, depth=self._depth, segmentation=self._segmentation,
                scene_option=self._scene_option, render_flag_overrides=self._render_flag_overrides,
            )

        return get_observation
