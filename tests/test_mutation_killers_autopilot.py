"""The mock's PX4 rules under planted bugs (docs/testing.md): GIVEN a state, WHEN a command or time, THEN PX4's
answer."""

from __future__ import annotations

import pytest
from test_autopilot_rules import air, flying, stream

from px4_sitl_mock.autopilot import AutopilotParams, CommandResult, FlightMode

# north [-1, 4] m, east [-2, 2] m: a point at 3 m is inside northwards and outside eastwards
ASYMMETRIC = AutopilotParams(takeoff_alt_m=1.5, fence_ne_m=(-1.0, 4.0, -2.0, 2.0))


@pytest.mark.parametrize(
    ("n", "e", "breached"),
    [(3.0, 0.0, False), (0.0, 3.0, True), (-1.5, 0.0, True), (0.0, -1.5, False), (0.0, -2.5, True)],
)
def test_the_fence_box_is_north_by_east_not_east_by_north(n: float, e: float, breached: bool) -> None:
    """GIVEN a fence box longer north than east
    WHEN the vehicle is at (n, e)
    THEN the fence is breached exactly when n is outside the north range or e outside the east range."""
    ap, t = flying(ASYMMETRIC)
    ap.step(t + 0.1, air(1.5, n, e))
    assert ap.fence_breached is breached
    assert any("Geofence breached" in text for _, text in ap.statustexts) is breached


def test_offboard_is_refused_when_a_long_enough_stream_has_stopped() -> None:
    """GIVEN setpoints streamed at 20 Hz for 1.2 s (enough proof of life), then nothing for 1 s
    WHEN OFFBOARD is requested
    THEN PX4 refuses it (TEMPORARILY_REJECTED): the stream must still be arriving, not only have run long enough."""
    ap, t = flying(ASYMMETRIC)
    t = stream(ap, t, 1.2)
    ap.step(t + 1.0, air())
    assert ap.set_mode(t + 1.0, FlightMode.OFFBOARD) is CommandResult.TEMPORARILY_REJECTED
    assert ap.mode is FlightMode.HOLD
    # and the same stream, still arriving, is accepted
    t = stream(ap, t + 1.0, 1.2)
    assert ap.set_mode(t, FlightMode.OFFBOARD) is CommandResult.ACCEPTED
