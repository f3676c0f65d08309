"""Tests import the mock-process helper by this name; it lives in svt_sim so the full-stack harness can use it too."""

from svt_sim.mock_process import *  # noqa: F403
from svt_sim.mock_process import __all__  # noqa: F401
