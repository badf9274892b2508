"""The world (MuJoCo tabletop, gripper, tools) and the dataset layer (LeRobot v3.0, crash-safe)."""

import os

# Offscreen rendering without a display; must be set before the first `import mujoco` anywhere.
os.environ.setdefault("MUJOCO_GL", "egl")
# Mesa's software rasteriser draws in the calling thread: its worker threads (one per core by default) cost more than
# they save on a 48x64 frame (step + render 267 frames/s against 236 alone, 596 against 514 for two processes side by
# side: benchmarks/results/render_threads.json). The pixels are the same (hashed for both settings).
os.environ.setdefault("LP_NUM_THREADS", "0")
# Nothing in gvf may reach the Hugging Face Hub (the machines are offline).
os.environ.setdefault("HF_HUB_OFFLINE", "1")
