"""Metrics over one run (a list of TickRecord), after the paper's section 4, plus the Theorem 1 quantities.

Definitions (each tick stands for the time until the next one; the last tick for the median period):
- V(t) = |(p_target - p_pursuer) - offset|, with the ground-truth target where the record has it, else the estimate.
- ae_m: time mean of V over the ticks where V is known.
- ftv: sum(frames_detected) / sum(frames).
- Stable mode: Mode.VISUAL. Loss episode: a run of RECOVERY / SEARCH / LOST / HOLD / PREDICT ticks entered from
  VISUAL; it is reacquired when it ends in VISUAL. (IDLE is "never seen yet", neither stable nor a loss.)
- k: the switches from a loss episode back into VISUAL. tau_as_s = T_s / (k - 1) with T_s the time in VISUAL (the
  paper's N0 = 1). With k <= 1 the definition bounds nothing: tau_as_s is None, meaning infinite.
- d_max_m: per loss episode, max |x(t) - x(t_start)| of the pursuer's coordinate x along the offset direction (north
  in the reference scenarios), t_start the episode's first tick; the maximum over episodes (0 when none).
- Theorem 1 (section 3): modes satisfy dV/dt <= -2 lambda V, so ln V falls with slope -2 lambda. lambda is fitted by
  least squares on ln V against t over the decaying part of each VISUAL segment (from its first tick to the tick of
  its smallest V, if that spans >= `_MIN_FIT_POINTS` ticks and V falls by >= `_MIN_DECAY_RATIO`), with one common
  slope and an intercept per segment. mu and c: the pairs (V at the last VISUAL tick before a loss, V at the first
  VISUAL tick after it) bound the jump V_i <= mu V_{i-1} + c; the LP below finds the tightest such upper envelope
  (least total slack) with mu >= 1, c >= 0. The condition tau_as > ln(mu + delta) / (2 lambda) is then checked.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linprog

from companion.core.params import Geofence
from companion.core.types import Mode, TickRecord

__all__ = ["LOSS_MODES", "STABLE_MODES", "RunMetrics", "compute_metrics", "fit_jump_envelope", "tracking_error_m"]

F64 = NDArray[np.float64]

STABLE_MODES = frozenset({Mode.VISUAL})
LOSS_MODES = frozenset({Mode.RECOVERY, Mode.SEARCH, Mode.LOST, Mode.HOLD, Mode.PREDICT})

_MIN_FIT_POINTS = 5
_MIN_DECAY_RATIO = 1.2  # V must fall by 20 % over the fitted part, or the segment says nothing about decay
_V_FLOOR_M = 1e-3  # below this, ln V is measurement noise


@dataclass(frozen=True)
class RunMetrics:
    duration_s: float
    n_ticks: int
    ae_m: float | None  # time mean of |e|, m
    ae_depth_m: float | None  # time mean of |e| along the offset's direction (range kept wrong), m
    ae_across_m: float | None  # ... across it (the target off the camera axis), m
    ftv: float | None  # fraction of frames with the target detected, 0..1
    frames: int
    frames_detected: int
    t_visual_s: float  # T_s: time in the stable (VISUAL) mode
    k_reacquisitions: int  # k: switches from a loss back into VISUAL
    tau_as_s: float | None  # T_s / (k - 1); None = infinite (k <= 1)
    d_max_m: float  # largest pursuer displacement along the offset direction during one loss episode
    switches: int  # mode changes between consecutive ticks
    loss_episodes: int  # VISUAL -> RECOVERY / SEARCH / LOST / HOLD
    unrecovered_episodes: int  # loss episodes that never returned to VISUAL
    time_to_reacquire_median_s: float | None
    time_to_reacquire_max_s: float | None
    lambda_1_s: float | None  # Theorem 1 decay rate in VISUAL (dV/dt <= -2 lambda V)
    lambda_segments: int  # VISUAL segments the fit used
    mu: float | None  # Theorem 1 multiplicative jump across a recovery
    c_m: float | None  # Theorem 1 additive jump, m
    jump_pairs: int  # (V out, V back in) pairs behind mu and c
    delta: float
    theorem_bound_s: float | None  # ln(mu + delta) / (2 lambda)
    theorem_holds: bool | None  # tau_as > theorem_bound_s (None: lambda could not be fitted)
    geofence_violations: int | None  # ticks with the pursuer outside the fence (None: no fence given)

    def to_dict(self) -> dict[str, float | int | bool | None]:
        """JSON-ready: non-finite numbers become None."""
        out: dict[str, float | int | bool | None] = {}
        for key, val in asdict(self).items():
            if isinstance(val, float) and not math.isfinite(val):
                val = None
            out[key] = val
        return out


def tracking_error_m(tick: TickRecord) -> float:
    """|(p_target - p_pursuer) - offset| for one tick: ground truth where known, else the estimate; NaN if neither."""
    p_t = tick.p_target_true_ned_m
    if not np.all(np.isfinite(p_t)):
        p_t = tick.p_target_est_ned_m
    e = (np.asarray(p_t, dtype=np.float64) - tick.p_pursuer_ned_m) - tick.offset_ned_m
    v = float(np.linalg.norm(e))
    return v if math.isfinite(v) else math.nan


def _tracking_errors_m(ticks: Sequence[TickRecord]) -> tuple[F64, F64, F64]:
    """`tracking_error_m` of every tick, and its parts along the offset's direction (depth: the camera axis when the
    pursuer faces the target) and across it, as array operations (a per-tick loop costs milliseconds per run)."""

    def stack(attr: str) -> F64:
        return np.array([getattr(tk, attr) for tk in ticks], dtype=np.float64).reshape(-1, 3)

    p_true, p_est = stack("p_target_true_ned_m"), stack("p_target_est_ned_m")
    p_t = np.where(np.all(np.isfinite(p_true), axis=1)[:, None], p_true, p_est)
    offset = stack("offset_ned_m")
    e = p_t - stack("p_pursuer_ned_m") - offset
    u = _units_or_north(offset)
    along = np.sum(e * u, axis=1)
    v: F64 = np.linalg.norm(e, axis=1)
    across: F64 = np.linalg.norm(e - along[:, None] * u, axis=1)
    depth: F64 = np.abs(along)
    for x in (v, depth, across):
        x[~np.isfinite(v)] = np.nan
    return v, depth, across


def fit_jump_envelope(v_prev: Sequence[float], v_next: Sequence[float]) -> tuple[float, float] | None:
    """The tightest (mu >= 1, c >= 0) with v_next[i] <= mu v_prev[i] + c for all i: minimise the total slack
    sum(mu v_prev + c - v_next), i.e. mu sum(v_prev) + n c, as a linear programme. Ties go to the smaller mu."""
    vp = np.asarray(v_prev, dtype=np.float64)
    vn = np.asarray(v_next, dtype=np.float64)
    if vp.size == 0 or vp.size != vn.size:
        return None
    n = vp.size
    cost = np.array([vp.sum() * (1.0 + 1e-9) + 1e-12, float(n)])
    a_ub = np.column_stack([-vp, -np.ones(n)])
    res = linprog(cost, A_ub=a_ub, b_ub=-vn, bounds=[(1.0, None), (0.0, None)], method="highs")
    if not res.success:
        return None
    mu, c = (float(x) for x in res.x)
    return mu, max(0.0, c)


def compute_metrics(ticks: Sequence[TickRecord], *, delta: float = 0.1, geofence: Geofence | None = None) -> RunMetrics:
    if not (math.isfinite(delta) and delta > 0):
        raise ValueError(f"delta must be > 0, got {delta}")
    n = len(ticks)
    t = np.array([tk.t_s for tk in ticks], dtype=np.float64)
    modes = [tk.mode for tk in ticks]
    w = _tick_weights(t)
    v, depth, across = _tracking_errors_m(ticks)
    ae, ae_depth, ae_across = (_time_mean(w, x) for x in (v, depth, across))
    frames = sum(tk.frames for tk in ticks)
    frames_detected = sum(tk.frames_detected for tk in ticks)
    ftv = frames_detected / frames if frames > 0 else None

    visual = np.array([m in STABLE_MODES for m in modes], dtype=bool)
    t_visual = float(np.sum(w[visual]))
    switches = sum(1 for i in range(1, n) if modes[i] is not modes[i - 1])

    episodes = _loss_episodes(modes)
    k = sum(1 for _, end in episodes if end is not None)
    tau_as = t_visual / (k - 1) if k >= 2 else None
    reacq = [float(t[end] - t[start]) for start, end in episodes if end is not None]

    d_max = 0.0
    for start, end in episodes:
        stop = end if end is not None else _episode_stop(modes, start)
        u = _units_or_north(np.asarray(ticks[start].offset_ned_m, dtype=np.float64).reshape(1, 3))[0]
        x = np.array([float(np.dot(ticks[i].p_pursuer_ned_m, u)) for i in range(start, stop)])
        x = x[np.isfinite(x)]
        if x.size:
            d_max = max(d_max, float(np.max(np.abs(x - x[0]))))

    lam, n_seg = _fit_lambda(t, v, visual)

    pairs_prev: list[float] = []
    pairs_next: list[float] = []
    for start, end in episodes:
        if end is None or start == 0:
            continue
        vp, vn = v[start - 1], v[end]
        if math.isfinite(vp) and math.isfinite(vn):
            pairs_prev.append(float(vp))
            pairs_next.append(float(vn))
    env = fit_jump_envelope(pairs_prev, pairs_next)
    mu, c = env if env is not None else (None, None)

    bound: float | None = None
    holds: bool | None = None
    if lam is not None:
        if lam <= 0:
            holds = False
        else:
            if mu is not None:
                bound = math.log(mu + delta) / (2.0 * lam)
            holds = True if tau_as is None else (bound is not None and tau_as > bound)

    violations = None
    if geofence is not None:
        violations = sum(1 for tk in ticks if not geofence.contains(tk.p_pursuer_ned_m))

    return RunMetrics(
        duration_s=float(t[-1] - t[0] + w[-1]) if n else 0.0,
        n_ticks=n,
        ae_m=ae,
        ae_depth_m=ae_depth,
        ae_across_m=ae_across,
        ftv=ftv,
        frames=frames,
        frames_detected=frames_detected,
        t_visual_s=t_visual,
        k_reacquisitions=k,
        tau_as_s=tau_as,
        d_max_m=d_max,
        switches=switches,
        loss_episodes=len(episodes),
        unrecovered_episodes=sum(1 for _, end in episodes if end is None),
        time_to_reacquire_median_s=statistics.median(reacq) if reacq else None,
        time_to_reacquire_max_s=max(reacq) if reacq else None,
        lambda_1_s=lam,
        lambda_segments=n_seg,
        mu=mu,
        c_m=c,
        jump_pairs=len(pairs_prev),
        delta=delta,
        theorem_bound_s=bound,
        theorem_holds=holds,
        geofence_violations=violations,
    )


def _tick_weights(t: F64) -> F64:
    """The time each tick stands for: until the next tick; the last one for the median period."""
    if t.size == 0:
        return np.zeros(0)
    if t.size == 1:
        return np.zeros(1)
    d = np.clip(np.diff(t), 0.0, None)
    return np.append(d, float(np.median(d)))


def _loss_episodes(modes: Sequence[Mode]) -> list[tuple[int, int | None]]:
    """(first tick of the episode, first VISUAL tick after it or None) for each loss entered from VISUAL."""
    out: list[tuple[int, int | None]] = []
    i = 1
    n = len(modes)
    while i < n:
        if modes[i] in LOSS_MODES and modes[i - 1] in STABLE_MODES:
            j = _episode_stop(modes, i)
            out.append((i, j if j < n and modes[j] in STABLE_MODES else None))
            i = j
        else:
            i += 1
    return out


def _episode_stop(modes: Sequence[Mode], start: int) -> int:
    j = start
    while j < len(modes) and modes[j] in LOSS_MODES:
        j += 1
    return j


def _time_mean(w: F64, x: F64) -> float | None:
    """The time mean of x over its known ticks (None: none known)."""
    known = np.isfinite(x)
    if not known.any():
        return None
    wk = float(np.sum(w[known]))
    return float(np.sum(w[known] * x[known]) / wk) if wk > 0 else float(np.mean(x[known]))


def _units_or_north(offset: F64) -> F64:
    """Each row's unit vector; north where the offset is zero or unknown."""
    norm = np.linalg.norm(offset, axis=1)
    ok = (np.isfinite(norm) & (norm > 1e-9))[:, None]
    return np.where(ok, offset / np.where(ok[:, 0], norm, 1.0)[:, None], np.array([1.0, 0.0, 0.0]))


def _fit_lambda(t: F64, v: F64, visual: NDArray[np.bool_]) -> tuple[float | None, int]:
    """Pooled least squares of ln V on t (common slope, one intercept per segment) over each VISUAL segment's
    decaying part; lambda = -slope / 2."""
    sxy = 0.0
    sxx = 0.0
    used = 0
    n = t.size
    i = 0
    while i < n:
        if not visual[i]:
            i += 1
            continue
        j = i
        while j < n and visual[j]:
            j += 1
        seg_t, seg_v = t[i:j], v[i:j]
        ok = np.isfinite(seg_v) & (seg_v > _V_FLOOR_M)
        seg_t, seg_v = seg_t[ok], seg_v[ok]
        if seg_v.size >= _MIN_FIT_POINTS:
            m = int(np.argmin(seg_v))
            tt, vv = seg_t[: m + 1], seg_v[: m + 1]
            if tt.size >= _MIN_FIT_POINTS and vv[0] / vv[-1] >= _MIN_DECAY_RATIO:
                y = np.log(vv)
                dt = tt - tt.mean()
                sxy += float(np.sum(dt * (y - y.mean())))
                sxx += float(np.sum(dt * dt))
                used += 1
        i = j
    if used == 0 or sxx <= 0:
        return None, 0
    return -0.5 * sxy / sxx, used
