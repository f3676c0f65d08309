"""The service's supervisor: a pure state machine from triggers (commands, vehicle events, errors) to actions.

The service feeds it what happened and carries out the actions it returns; nothing here talks to the vehicle. Three
rules a pilot relies on are enforced here, where a test can pin them:
- after the pilot (or a failsafe) takes the vehicle out of OFFBOARD, the supervisor never re-enters OFFBOARD on its
  own: only an explicit `start` command does. The takeover stands across a landing: a `start` from the ground after
  it takes off and holds, and only the next `start`, in the air, starts tracking;
- a service that starts while the vehicle is already flying (a restart in flight) holds back and waits for a
  command; `auto_takeoff` applies only on the ground, and `auto_start` only to a flight this service took off;
- hands off: from a takeover (or a restart in flight) until a command of the ground's (start, land), a stop
  (SIGTERM, `stop`) exits without the configured Hold or Land: the vehicle is the pilot's or a failsafe's. A low
  battery still lands it (below): a vehicle that nobody may be flying must come down.
Two more protect the vehicle from the companion's own assumptions:
- a failed pre-flight check (companion/preflight.py) keeps the service out of READY for good: nothing arms;
- a battery below `low_battery_fraction` stops tracking and lands (once), and no new flight starts.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

__all__ = ["Action", "State", "StopAction", "Supervisor", "Transition", "Trigger"]


class State(enum.Enum):
    WAITING_FOR_AUTOPILOT = "waiting_for_autopilot"
    PREFLIGHT_FAILED = "preflight_failed"  # the autopilot's parameters make a companion failure unsafe
    READY = "ready"
    ARMING = "arming"
    TAKING_OFF = "taking_off"
    TRACKING = "tracking"
    HOLDING = "holding"
    LANDING = "landing"
    LANDED = "landed"
    FAILSAFE = "failsafe"


class StopAction(str, enum.Enum):
    """What a flying vehicle does on stop (SIGTERM, a `stop` command) or when the target is lost for good. The values
    are the config's spellings (supervisor.on_stop, supervisor.lost_action)."""

    HOLD = "hold"
    LAND = "land"

    def __str__(self) -> str:
        return self.value


class Trigger(enum.Enum):
    AUTOPILOT_CONNECTED = "autopilot_connected"
    AUTOPILOT_CONNECTED_IN_AIR = "autopilot_connected_in_air"
    PREFLIGHT_FAILED = "preflight_failed"
    AUTOPILOT_LOST = "autopilot_lost"
    CMD_START = "cmd_start"
    CMD_STOP = "cmd_stop"
    CMD_HOLD = "cmd_hold"
    CMD_LAND = "cmd_land"
    ARMED = "armed"
    AIRBORNE = "airborne"
    OFFBOARD_STARTED = "offboard_started"
    PILOT_TOOK_OVER = "pilot_took_over"
    TARGET_LOST_TOO_LONG = "target_lost_too_long"
    GEOFENCE = "geofence"
    LOW_HEALTH = "low_health"
    LOW_BATTERY = "low_battery"
    READY_TIMEOUT = "ready_timeout"  # connected, but the autopilot sent no usable telemetry in time
    LANDED = "landed"
    ERROR = "error"
    SHUTDOWN = "shutdown"


class Action(enum.Enum):
    ARM = "arm"
    TAKEOFF = "takeoff"
    START_OFFBOARD = "start_offboard"
    HOLD = "hold"  # stop commanding and put the vehicle in Hold
    STOP_COMMANDING = "stop_commanding"  # stop sending setpoints, leave the mode to whoever changed it
    LAND = "land"
    EXIT = "exit"


@dataclass(frozen=True)
class Transition:
    t_s: float
    src: State
    dst: State
    trigger: Trigger
    detail: str


@dataclass
class Supervisor:
    auto_takeoff: bool = False  # arm and take off by itself once the autopilot is ready
    auto_start: bool = False  # start tracking by itself once airborne after its own takeoff
    on_stop: StopAction = StopAction.HOLD  # what SIGTERM / SIGINT or a `stop` command does to a flying vehicle
    lost_action: StopAction = StopAction.HOLD  # when the tracker has lost the target for good
    low_battery_fraction: float = 0.0  # remaining charge below this -> stop tracking and land (0: never)
    lost_timeout_s: float = 20.0  # the tracker in LOST this long while tracking -> lost_action
    state: State = State.WAITING_FOR_AUTOPILOT
    history: list[Transition] = field(default_factory=list)
    _start_requested: bool = False  # a `start` from the ground means: take off, then track
    _pilot_took_over: bool = False
    _hands_off: bool = False  # the pilot, a failsafe or nobody known flies it: no mode of ours until a command
    _battery_low: bool = False
    _not_ready: bool = False  # FAILSAFE because the autopilot never became ready: nothing was armed

    def __post_init__(self) -> None:
        for name in ("on_stop", "lost_action"):
            try:
                setattr(self, name, StopAction(getattr(self, name)))
            except ValueError:
                raise ValueError(f"supervisor {name} must be 'hold' or 'land', got {getattr(self, name)!r}") from None

    @property
    def flying(self) -> bool:
        if self._not_ready:
            return False
        return self.state in (State.TAKING_OFF, State.TRACKING, State.HOLDING, State.LANDING, State.FAILSAFE)

    @property
    def hands_off(self) -> bool:
        """Whether the vehicle is the pilot's or a failsafe's (a takeover, a restart in flight) and no command of
        the ground's has given it back: a stop then leaves the vehicle's mode alone."""
        return self._hands_off

    @property
    def battery_low(self) -> bool:
        return self._battery_low

    def low_battery(self, fraction: float | None) -> str | None:
        """The autopilot's remaining charge (None: not known). The first time it is below low_battery_fraction,
        the reason to hand to handle(Trigger.LOW_BATTERY, ...); None otherwise."""
        if self._battery_low or fraction is None or not fraction < self.low_battery_fraction:
            return None
        return f"battery {100 * fraction:.0f} % below {100 * self.low_battery_fraction:.0f} %"

    def _go(self, t_s: float, dst: State, trig: Trigger, detail: str) -> None:
        if dst is not self.state:
            self.history.append(Transition(t_s, self.state, dst, trig, detail))
            self.state = dst

    def tick_trigger(self, *, lost_for_s: float | None, outside_geofence: bool) -> tuple[Trigger, str] | None:
        """What the control tick's findings call for while tracking (carry it out with `handle`): the pursuer
        outside the geofence -> GEOFENCE; the target lost (the tracker in LOST) for lost_timeout_s ->
        TARGET_LOST_TOO_LONG."""
        if self.state is not State.TRACKING:
            return None
        if outside_geofence:
            return Trigger.GEOFENCE, "pursuer outside the geofence"
        if lost_for_s is not None and lost_for_s >= self.lost_timeout_s:
            return Trigger.TARGET_LOST_TOO_LONG, f"target lost for {lost_for_s:.0f} s"
        return None

    def handle(self, t_s: float, trig: Trigger, detail: str = "") -> list[Action]:
        """Apply one trigger; return the actions to carry out, in order."""
        s = self.state
        T = Trigger
        if s is State.WAITING_FOR_AUTOPILOT and trig is T.READY_TIMEOUT:
            self._not_ready = True
            self._go(t_s, State.FAILSAFE, trig, detail or "autopilot not ready")
            return []
        if self._not_ready and s is State.FAILSAFE:
            # nothing was armed or flown: this is still the wait for the autopilot, in the open
            if trig is T.SHUTDOWN:
                return [Action.STOP_COMMANDING, Action.EXIT]
            if trig in (T.AUTOPILOT_CONNECTED, T.AUTOPILOT_CONNECTED_IN_AIR, T.PREFLIGHT_FAILED):
                self._not_ready = False
                self._go(t_s, State.WAITING_FOR_AUTOPILOT, trig, "autopilot ready after all")
                s = self.state
            else:
                return []
        if trig is T.SHUTDOWN:
            if s in (State.TRACKING, State.HOLDING, State.TAKING_OFF, State.FAILSAFE) and not self._hands_off:
                if self.on_stop is StopAction.LAND:
                    self._go(t_s, State.LANDING, trig, detail)
                    return [Action.LAND, Action.EXIT]
                self._go(t_s, State.HOLDING, trig, detail)
                return [Action.HOLD, Action.EXIT]
            if s is State.LANDING:
                return [Action.EXIT]
            return [Action.STOP_COMMANDING, Action.EXIT]
        if trig is T.AUTOPILOT_LOST:
            if s is State.TRACKING:
                self._go(t_s, State.FAILSAFE, trig, detail or "autopilot link lost")
            return [Action.STOP_COMMANDING]
        if trig is T.LOW_BATTERY:
            self._battery_low = True
            if self.flying and s is not State.LANDING:
                self._go(t_s, State.LANDING, trig, detail)
                return [Action.LAND]
            return []
        if s is State.PREFLIGHT_FAILED:
            return []  # nothing flies: the parameters must be fixed and the service restarted
        if s is State.WAITING_FOR_AUTOPILOT:
            if trig is T.PREFLIGHT_FAILED:
                self._go(t_s, State.PREFLIGHT_FAILED, trig, detail)
                return []
            if trig is T.AUTOPILOT_CONNECTED:
                self._go(t_s, State.READY, trig, detail)
                if self.auto_takeoff and not self._battery_low:
                    self._start_requested = self.auto_start
                    self._go(t_s, State.ARMING, T.CMD_START, "auto_takeoff")
                    return [Action.ARM]
            elif trig is T.AUTOPILOT_CONNECTED_IN_AIR:
                # a restart in flight: hands off until someone says start
                self._hands_off = True
                self._go(t_s, State.HOLDING, trig, detail or "vehicle already in the air")
            return []
        if trig is T.CMD_LAND and s in (State.TRACKING, State.HOLDING, State.TAKING_OFF, State.FAILSAFE):
            self._hands_off = False
            self._go(t_s, State.LANDING, trig, detail)
            return [Action.LAND]
        if trig in (T.LOW_HEALTH,) and self.flying and s is not State.LANDING:
            self._go(t_s, State.LANDING, trig, detail)
            return [Action.LAND]
        if trig is T.ERROR:
            if s is State.TRACKING:
                self._go(t_s, State.FAILSAFE, trig, detail)
                return [Action.HOLD]
            if s is State.ARMING:  # refused on the ground: nothing is flying
                self._go(t_s, State.READY, trig, detail)
                return []
            if s is State.TAKING_OFF:
                self._go(t_s, State.FAILSAFE, trig, detail)
                return [Action.HOLD]
            return []
        if s in (State.READY, State.LANDED) and trig is T.CMD_START and not self._battery_low:
            self._hands_off = False
            self._start_requested = True
            self._go(t_s, State.ARMING, trig, detail)
            return [Action.ARM]
        if s is State.ARMING and trig is T.ARMED:
            self._go(t_s, State.TAKING_OFF, trig, detail)
            return [Action.TAKEOFF]
        if s is State.TAKING_OFF and trig is T.AIRBORNE:
            if self._start_requested and not self._pilot_took_over:
                return [Action.START_OFFBOARD]
            self._go(t_s, State.HOLDING, trig, "airborne, waiting for start")
            return []
        if trig is T.OFFBOARD_STARTED and s in (State.TAKING_OFF, State.HOLDING, State.FAILSAFE):
            self._hands_off = False  # we command it again
            self._go(t_s, State.TRACKING, trig, detail)
            return []
        if trig is T.CMD_START and s in (State.HOLDING, State.FAILSAFE):
            self._pilot_took_over = False  # an explicit start is the only way back into OFFBOARD
            self._hands_off = False
            return [Action.START_OFFBOARD]
        if trig is T.PILOT_TOOK_OVER and s in (State.TRACKING, State.TAKING_OFF, State.HOLDING, State.FAILSAFE):
            self._pilot_took_over = self._hands_off = True
            if s is State.FAILSAFE:  # e.g. a start from failsafe that the pilot overruled: nothing is commanded
                return []
            self._go(t_s, State.FAILSAFE, trig, detail or "pilot took over")
            return [Action.STOP_COMMANDING]
        if s is State.TRACKING and trig in (T.CMD_HOLD, T.CMD_STOP, T.TARGET_LOST_TOO_LONG, T.GEOFENCE):
            how = {T.CMD_STOP: self.on_stop, T.TARGET_LOST_TOO_LONG: self.lost_action}.get(trig, StopAction.HOLD)
            if how is StopAction.LAND:
                self._go(t_s, State.LANDING, trig, detail)
                return [Action.LAND]
            self._go(t_s, State.HOLDING, trig, detail)
            return [Action.HOLD]
        if trig is T.LANDED and s in (State.LANDING, State.HOLDING, State.FAILSAFE, State.TAKING_OFF):
            self._start_requested = False
            self._go(t_s, State.LANDED, trig, detail)
            return []
        return []
