"""DexFuture: hierarchical future-state visuomotor targeting for bimanual dexterous tool use."""

import os as _os

# MuJoCo picks its OpenGL backend when it is first imported: default to headless EGL so offscreen
# rendering works on machines without a display (set MUJOCO_GL yourself to override).
_os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
