import os

# MuJoCo chooses its GL backend at import: headless EGL before any test imports mujoco.
os.environ.setdefault("MUJOCO_GL", "egl")
