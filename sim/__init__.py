"""The simulated robot: MuJoCo plant, emulated module firmware, scenarios."""
import os

# As in mrr_hil/__init__.py: the simulator never renders, so mujoco need not load GLFW.
os.environ.setdefault("MUJOCO_GL", "disable")
