"""Tests import the broker helper by this name; it lives in svt_sim so the full-stack harness can use it too."""

from svt_sim.mosquitto import *  # noqa: F403
from svt_sim.mosquitto import __all__  # noqa: F401
