"""px4-sitl-mock: a PX4-like autopilot over MAVLink (UDP, and a serial device) with a simulated world and camera.

Once ready it prints one JSON line on stdout, e.g.
    {"mavlink": "udp://127.0.0.1:40123", "camera": "tcp://127.0.0.1:40124", "control": "tcp://127.0.0.1:40125"}
and runs until SIGINT / SIGTERM (or `quit` on the control port). Bad flags: one line on stderr, exit code 2.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import time
from collections.abc import Sequence
from types import FrameType

import numpy as np

from companion.argtypes import FPS_MAX, add_version, number, positive_float, seed
from companion.core.params import Geofence
from companion.core.validation import one_line
from px4_sitl_mock.autopilot import PX4_PARAM_BY_NAME, AutopilotParams, FenceAction, with_param
from px4_sitl_mock.camera_server import CameraServer
from px4_sitl_mock.mavlink_mock import Faults, MockAutopilot, open_serial
from px4_sitl_mock.world import World, WorldParams, make_renderer
from svt_world.scenarios import SCENARIOS, TargetTrajectory, target_trajectory

__all__ = ["main", "parse_host_port"]


class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        raise _UsageError(message)


def parse_host_port(text: str, what: str) -> tuple[str, int]:
    host, sep, port_s = text.rpartition(":")
    if not sep or not host or not port_s.isdigit() or not 0 <= int(port_s) < 65536:
        raise _UsageError(f"{what} must be HOST:PORT with a port in 0..65535, got {text!r}")
    return host.strip("[]"), int(port_s)


def parse_serial(text: str) -> tuple[str, int]:
    """PATH[:BAUD] -> (path, baud); the baud defaults to 921600 (a TELEM port's usual rate on a companion)."""
    path, sep, baud = text.rpartition(":")
    if sep and baud.isdigit() and path:
        return path, int(baud)
    if sep and not baud.isdigit() and path and not text.startswith("/"):
        raise _UsageError(f"--serial must be PATH[:BAUD], got {text!r}")
    return text, 921600


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="px4-sitl-mock", description=__doc__.splitlines()[0] if __doc__ else None)
    add_version(p)
    net = p.add_argument_group("network")
    net.add_argument("--bind", metavar="HOST:PORT", help="bind this UDP port (0: a free one) and talk to whoever sends")
    net.add_argument(
        "--target", metavar="HOST:PORT", default="127.0.0.1:14540", help="without --bind: send here, like PX4 SITL"
    )
    net.add_argument(
        "--serial",
        metavar="PATH[:BAUD]",
        help="also speak MAVLink on this serial device (default baud 921600), as a drone's TELEM port does",
    )
    net.add_argument("--camera-bind", metavar="HOST:PORT", default="127.0.0.1:0", help="the camera's TCP port")
    w = p.add_argument_group("world")
    w.add_argument("--scenario", choices=SCENARIOS, help="the target's reference trajectory (default: ellip)")
    w.add_argument("--offset", type=positive_float(), default=1.0, help="start this far (m) south of the target")
    w.add_argument("--target-csv", metavar="PATH", help="replay this t_s,north_m,east_m,down_m trajectory instead")
    w.add_argument(
        "--speed-scale", type=positive_float(), default=1.0, help="play the target's trajectory this much faster"
    )
    w.add_argument("--speed", type=positive_float(20.0), default=1.0, help="world seconds per real second")
    w.add_argument(
        "--target-start",
        choices=("offboard", "now"),
        default="offboard",
        help="the target hovers at its start until the pursuer first enters OFFBOARD (default), or starts now",
    )
    w.add_argument("--camera-fps", type=positive_float(FPS_MAX), default=100.0, help="camera frame rate")
    w.add_argument("--camera-render", choices=("rendered", "flat"), default="rendered", help="frame content")
    w.add_argument("--no-camera", action="store_true", help="serve no camera")
    w.add_argument("--seed", type=seed, default=0, help="seed of the camera noise and the fault injection")
    a = p.add_argument_group("autopilot (PX4 parameters)")
    a.add_argument(
        "--takeoff-alt", type=positive_float(), default=1.5, help="MIS_TAKEOFF_ALT, m (PX4's default is 2.5)"
    )
    a.add_argument("--offboard-loss-s", type=positive_float(), default=1.0, help="COM_OF_LOSS_T, s")
    a.add_argument("--disarm-land-s", type=positive_float(), default=2.0, help="COM_DISARM_LAND, s")
    a.add_argument(
        "--geofence",
        metavar="N_MIN,N_MAX,E_MIN,E_MAX,ALT_MIN,ALT_MAX",
        default="-2.8,2.8,-2.7,2.7,0,3",
        help="the fence box (the room by default); ALT_MIN is not enforced (PX4 has no floor fence); 'none': off",
    )
    a.add_argument(
        "--fence-action", choices=("hold", "land"), default="hold", help="GF_ACTION: what a fence breach does"
    )
    a.add_argument(
        "--battery-endurance-s",
        type=positive_float(),
        default=900.0,
        help="the battery goes from full to empty in this much armed time (s)",
    )
    a.add_argument(
        "--param",
        dest="params",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help=f"set a PX4 parameter at boot (repeatable): {', '.join(sorted(PX4_PARAM_BY_NAME))}",
    )
    a.add_argument(
        "--heartbeat-hz",
        type=number(0.2, 50.0),
        default=1.0,
        help="HEARTBEAT rate, which carries the flight mode (PX4 sends a constant 1 Hz)",
    )
    a.add_argument("--home", metavar="LAT,LON,ALT", default="47.397742,8.545594,488.0", help="home position")
    f = p.add_argument_group("fault injection (also at runtime on the control port)")
    f.add_argument(
        "--packet-loss", type=number(0.0, 1.0), default=0.0, help="drop this fraction of datagrams, both directions"
    )
    f.add_argument(
        "--link-latency-s", type=number(0.0, 5.0), default=0.0, help="delay every datagram this long, each direction"
    )
    f.add_argument(
        "--link-jitter-s",
        type=number(0.0, 1.0),
        default=0.0,
        help="delay every datagram a further 0..this long (uniform, in order), each direction",
    )
    f.add_argument("--withhold-acks", action="store_true", help="execute commands but never send COMMAND_ACK")
    return p


def _build(args: argparse.Namespace) -> tuple[World, CameraServer | None, MockAutopilot]:
    fence_ne: tuple[float, float, float, float] | None = None
    fence_alt: float | None = None
    if args.geofence.strip().lower() != "none":
        try:
            g = Geofence.parse(args.geofence)
        except ValueError as exc:
            raise _UsageError(f"--geofence: {one_line(exc)}") from None
        fence_ne, fence_alt = (g.north_min_m, g.north_max_m, g.east_min_m, g.east_max_m), g.alt_max_m
    try:
        lat, lon, alt = (float(x) for x in args.home.split(","))
    except ValueError:
        raise _UsageError(f"--home must be LAT,LON,ALT, got {args.home!r}") from None
    if not (abs(lat) <= 90 and abs(lon) <= 180 and math.isfinite(alt)):
        raise _UsageError(f"--home out of range: {args.home!r}")
    target: TargetTrajectory
    try:
        if args.target_csv and args.scenario:
            raise _UsageError("--scenario and --target-csv: give one (the replayed trajectory replaces the scenario)")
        # as the simulator flies it: the replay played --speed-scale times faster too
        target = target_trajectory(args.scenario or "ellip", args.target_csv, args.speed_scale)
        ap = AutopilotParams(
            takeoff_alt_m=args.takeoff_alt,
            offboard_loss_s=args.offboard_loss_s,
            disarm_land_s=args.disarm_land_s,
            fence_ne_m=fence_ne,
            fence_alt_max_m=fence_alt,
            fence_action=FenceAction[args.fence_action.upper()],
            battery_endurance_s=args.battery_endurance_s,
        )
        for item in args.params:
            name, sep, value = item.partition("=")
            if not sep:
                raise _UsageError(f"--param must be NAME=VALUE, got {item!r}")
            try:
                ap = with_param(ap, name.strip().upper(), float(value))
            except ValueError as exc:
                raise _UsageError(f"--param {item}: {exc}") from None
        params = WorldParams(offset_m=args.offset, speed=args.speed, autopilot=ap, target_start=args.target_start)
    except ValueError as exc:
        raise _UsageError(one_line(exc)) from None
    bind = parse_host_port(args.bind, "--bind") if args.bind else None
    tgt = parse_host_port(args.target, "--target")
    cam_host, cam_port = parse_host_port(args.camera_bind, "--camera-bind")
    serial_path, serial_baud = parse_serial(args.serial) if args.serial else ("", 0)
    rng = np.random.default_rng(args.seed)
    world = World(params, target, time.monotonic())
    camera = None
    serial_fd = None
    try:
        if serial_path:
            try:
                serial_fd = open_serial(serial_path, serial_baud)
            except (OSError, ValueError) as exc:
                raise _UsageError(f"--serial {args.serial}: {getattr(exc, 'strerror', None) or exc}") from None
        if not args.no_camera:
            try:
                renderer = make_renderer(args.camera_render, world.camera_model, rng, args.camera_fps)
            except ValueError as exc:  # e.g. a frame rate the rendered camera's exposure cannot keep
                raise _UsageError(f"--camera-fps {args.camera_fps:g}: {one_line(exc)}") from None
            cam_rng = np.random.default_rng(args.seed + 2)
            camera = CameraServer(world, renderer, args.camera_fps, cam_host, cam_port, rng=cam_rng)
        mock = MockAutopilot(
            world,
            camera,
            bind=bind,
            target=tgt,
            serial_fd=serial_fd,
            serial_path=serial_path,
            faults=Faults(args.packet_loss, args.link_latency_s, args.withhold_acks, args.link_jitter_s),
            rng=np.random.default_rng(args.seed + 1),
            home_lat_lon_alt=(lat, lon, alt),
            heartbeat_hz=args.heartbeat_hz,
        )
    except (OSError, _UsageError) as exc:
        if camera is not None:
            camera.close()
        if isinstance(exc, _UsageError):
            raise
        if serial_fd is not None:
            os.close(serial_fd)
        raise _UsageError(f"cannot open the network ports: {exc.strerror or exc}") from None
    return world, camera, mock


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        _world, camera, mock = _build(args)
    except _UsageError as exc:
        print(f"px4-sitl-mock: {exc}", file=sys.stderr)
        return 2

    def _on_signal(signum: int, frame: FrameType | None) -> None:
        mock.stop()

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    host, port = mock.address
    endpoints: dict[str, str] = {"mavlink": f"udp://{'127.0.0.1' if host == '0.0.0.0' else host}:{port}"}
    if mock.address[0] == "0.0.0.0" and not args.bind:
        endpoints["mavlink_target"] = f"udp://{args.target}"
    if camera is not None:
        camera.start()
        endpoints["camera"] = f"tcp://{camera.address[0]}:{camera.address[1]}"
    if mock.serial is not None:
        endpoints["serial"] = f"serial://{mock.serial.path}"
    endpoints["control"] = f"tcp://{mock.control_address[0]}:{mock.control_address[1]}"
    print(json.dumps(endpoints), flush=True)
    try:
        mock.run()
    finally:
        mock.close()
        if camera is not None:
            camera.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
