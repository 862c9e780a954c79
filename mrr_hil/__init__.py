"""mrr-hil: hardware-in-the-loop service for CAN-bus robot joint modules."""
import os
from importlib.metadata import PackageNotFoundError, version

# Nothing here renders: without this, `import mujoco` loads GLFW (a library search and ~0.2 s per
# process, ten times that in CI's emulated guest). Set MUJOCO_GL yourself to render.
os.environ.setdefault("MUJOCO_GL", "disable")

try:
    __version__ = version("mrr-hil")      # the one version: pyproject.toml's
except PackageNotFoundError:              # a checkout on sys.path that was never installed
    __version__ = "0+unknown"
