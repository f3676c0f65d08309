"""The full stack in real time: px4-sitl-mock (world, rendered camera, PX4-like autopilot) + `svt-companion run`
(the real MAVSDK client, the TCP camera) + a real Mosquitto, compared with the lockstep simulator on the same flight."""

from __future__ import annotations

from pathlib import Path

import pytest
from mosquitto import mosquitto_available

from companion import __version__
from companion.core.params import TrackerParams
from companion.flightlog import read_flight_log
from companion.schemas import validate
from svt_sim.fullstack import FullStackConfig, interval_stats, run_fullstack
from svt_sim.lockstep import SimConfig, run_flight

pytestmark = [
    pytest.mark.integration,
    pytest.mark.slow,
    pytest.mark.skipif(not mosquitto_available(), reason="mosquitto is not installed"),
]

DURATION_S = 30.0
STATUS_RATE_HZ = 5.0  # examples/sim.toml


def test_full_stack_flight_tracks_like_the_lockstep_simulator(tmp_path: Path) -> None:
    """Ellip-1.0, SVT, 30 s of tracking from the first OFFBOARD.

    Tolerance: AE within max(0.08 m, 50 %) of svt-sim's and FTV within 5 percentage points. The two flights share the
    core, the world and the rendered camera but not the rest: the full stack runs in real time on a shared machine
    (the tick, the camera and perception threads and MAVLink are scheduled by the OS, with a few ms of jitter, and
    late frames are dropped as newest-wins), its state comes from MAVLink telemetry rather than the simulator's
    truth, its camera noise is drawn from another seed and in another order, and its flight starts from the hover
    after the service's own takeoff rather than from the simulator's initial state. Measured here: 0.106 vs
    0.108 m and 100 % vs 100 % (30 s); a tracker that breaks (loses the target, oscillates, flies to the wrong
    standoff) is off by far more than the tolerance (AE >= 0.3 m, FTV well below 95 %).
    """
    fs = run_fullstack(FullStackConfig(duration_s=DURATION_S, out_dir=tmp_path / "fs", mqtt=True))
    service_log = (tmp_path / "fs" / "service.log").read_text(errors="replace")
    log_tail = service_log[-3000:]
    # what flew is on record: the service's first log line and the flight log's metadata name its version
    assert f"svt-companion {__version__}: vehicle sim1, tracker svt" in service_log, service_log[:2000]
    assert read_flight_log(fs.log_path).metadata["run"]["software_version"] == __version__
    # the service took off by itself and tracked: the mock stayed in OFFBOARD with the target moving
    states = [e["message"] for e in fs.events if e["kind"] == "state_change"]
    assert any(m.endswith("-> arming") for m in states), states
    assert "arming -> taking_off" in states and "taking_off -> tracking" in states, states
    modes = fs.extra["modes"]
    assert len(modes) > 100 and set(modes) == {"OFFBOARD"}, log_tail
    ticks = fs.ticks
    assert ticks[-1].t_s - ticks[0].t_s > DURATION_S - 2.0
    east = [tk.p_target_true_ned_m[1] for tk in ticks]
    assert max(east) - min(east) > 2.0  # the target crossed the view (Ellip: east within +-1.5 m)

    sim = run_flight(SimConfig(tracker=TrackerParams(kind="svt", offset_m=1.0), duration_s=DURATION_S))
    ae, ftv = fs.metrics["ae_m"], fs.metrics["ftv"]
    ae_sim, ftv_sim = sim.metrics["ae_m"], sim.metrics["ftv"]
    print(f"\nfull stack AE {ae:.3f} m FTV {100 * ftv:.1f} %; svt-sim AE {ae_sim:.3f} m FTV {100 * ftv_sim:.1f} %")
    print(f"setpoints at the mock: {fs.setpoints}")
    print(
        f"capture -> setpoint (ms): {fs.service_summary.get('frame_to_setpoint_ms')}; "
        f"tick interval (ms): {fs.service_summary.get('tick_interval_ms')}"
    )
    assert abs(ae - ae_sim) <= max(0.08, 0.5 * ae_sim), (ae, ae_sim)
    assert abs(ftv - ftv_sim) <= 0.05, (ftv, ftv_sim)
    # the setpoints reached the autopilot at the control rate (50 Hz) all along
    assert fs.setpoints["rate_hz"] is not None and abs(fs.setpoints["rate_hz"] - 50.0) < 5.0
    assert fs.service_summary["setpoints"] > 0.9 * 50.0 * DURATION_S

    # status at the configured rate, every message valid; events valid
    status_schema, event_schema = "status", "event"
    assert len(fs.status) > 0.8 * STATUS_RATE_HZ * (DURATION_S + 5.0)
    bad = [(s, err) for s in fs.status if (err := validate(s, status_schema))]
    assert bad == []
    assert [e for e in fs.events if validate(e, event_schema)] == []
    iv = interval_stats([s["t_s"] for s in fs.status])
    assert iv["rate_hz"] is not None and abs(iv["rate_hz"] - STATUS_RATE_HZ) < 0.1 * STATUS_RATE_HZ, iv
    assert iv["interval_max_ms"] is not None and iv["interval_max_ms"] < 3 * 1000.0 / STATUS_RATE_HZ, iv
    tracking = [s for s in fs.status if s["state"] == "tracking"]
    assert tracking and sum(s["mode"] == "visual" for s in tracking) > 0.9 * len(tracking)
    assert all(s["target_ned_m"] is not None for s in tracking)
    # retained availability: online while up, offline after the clean stop
    assert fs.extra["availability"] == ["online", "offline"]
    # a clean stop: exit 0, and the configured stop action (land) brought the vehicle down
    assert fs.service_exit == 0, log_tail
    final = fs.extra["mock_final"]
    assert final["landed"] == "ON_GROUND" and final["p_ned_m"][2] > -0.1, final


def test_full_stack_flies_svt_plus(tmp_path: Path) -> None:
    """SVT+ as the service's `tracker.kind`, 20 s of Ellip-1.0 at the paper's speed: the service tracks with it (its
    modes on MQTT are SVT+'s) about as the lockstep simulator's SVT+ does (same tolerance as above). The service's
    shaper flies the lower of its config and the envelope it read from the mock (PX4's defaults), the simulator's that
    same default envelope."""
    duration = 20.0
    fs = run_fullstack(FullStackConfig(tracker="svt-plus", duration_s=duration, out_dir=tmp_path / "fs", mqtt=True))
    assert set(fs.extra["modes"]) == {"OFFBOARD"}
    tracking = [s for s in fs.status if s["state"] == "tracking"]
    assert tracking and sum(s["mode"] == "visual" for s in tracking) > 0.9 * len(tracking)
    sim = run_flight(SimConfig(tracker=TrackerParams(kind="svt-plus", offset_m=1.0), duration_s=duration))
    ae, ae_sim = fs.metrics["ae_m"], sim.metrics["ae_m"]
    print(f"\nSVT+ full stack AE {ae:.3f} m FTV {fs.metrics['ftv']:.3f}; svt-sim AE {ae_sim:.3f} m")
    assert abs(ae - ae_sim) <= max(0.08, 0.5 * ae_sim), (ae, ae_sim)
    assert abs(fs.metrics["ftv"] - sim.metrics["ftv"]) <= 0.05
