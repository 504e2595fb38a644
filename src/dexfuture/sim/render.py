"""Offscreen RGB rendering of the egocentric camera (EGL on headless machines).

Shadows, reflections and the skybox are off, and the model's render quality is lowered to
:data:`FAST_QUALITY` (no MSAA, coarse primitive tessellation): a 224² frame of a task scene took 3.0 ms
instead of 21.1 ms at MuJoCo's defaults on 2 cores (llvmpipe), mean pixel change 0.7 grey levels, at
edges. Recorded demos and live rollouts render the same way, so a predictor sees the pixels it trained on.
"""

from __future__ import annotations

import mujoco
import numpy as np

#: ``model.vis.quality`` fields set before the GL context is made (MuJoCo defaults: 4, 28, 16)
FAST_QUALITY = {"offsamples": 0, "numslices": 12, "numstacks": 6}


class EgoRenderer:
    """Renders ``camera`` of a scene's model at ``height × width`` → uint8 (H, W, 3).

    One renderer owns one OpenGL context; create it once per process/model and reuse it. It sets the
    model's ``vis.quality`` to :data:`FAST_QUALITY` (visual fields only; physics is unaffected).
    """

    def __init__(self, model: mujoco.MjModel, *, height: int = 224, width: int = 224, camera: str = "ego"):
        self._model = model
        for name, value in FAST_QUALITY.items():
            setattr(model.vis.quality, name, value)
        self._renderer = mujoco.Renderer(model, height=height, width=width)
        flags = self._renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = False
        self.camera = camera
        self.height = height
        self.width = width

    def render(self, data: mujoco.MjData) -> np.ndarray:
        # camera and light poses are derived in mj_camlight, which mj_kinematics alone skips: without
        # this a pose written with ``forward=False`` would render from a camera at the world origin
        mujoco.mj_camlight(self._model, data)
        self._renderer.update_scene(data, camera=self.camera)
        return self._renderer.render().copy()

    def close(self) -> None:
        self._renderer.close()

    def __enter__(self) -> EgoRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
