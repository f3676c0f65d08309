"""The SVT companion: the service that flies the Switched Visual Tracker on the drone, and its tools."""

from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _version

try:
    __version__ = _version("svt-companion")
except PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"
