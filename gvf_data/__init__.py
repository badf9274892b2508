"""The world (MuJoCo tabletop, gripper, tools) and the dataset layer (LeRobot v3.0, crash-safe)."""

import os

# Offscreen rendering without a display; must be set before the first `import mujoco` anywhere.
os.environ.setdefault("MUJOCO_GL", "egl")
# Nothing in gvf may reach the Hugging Face Hub (the machines are offline).
os.environ.setdefault("HF_HUB_OFFLINE", "1")
