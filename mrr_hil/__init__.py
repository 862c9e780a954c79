"""mrr-hil: hardware-in-the-loop service for CAN-bus robot joint modules."""
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("mrr-hil")      # the one version: pyproject.toml's
except PackageNotFoundError:              # a checkout on sys.path that was never installed
    __version__ = "0+unknown"
