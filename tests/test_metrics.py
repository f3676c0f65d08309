"""Run metrics on synthetic tick lists whose answers are known by hand."""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np
import pytest

from companion.core.params import Geofence
from companion.core.types import Mode, TickRecord
from companion.evaluation.metrics import compute_metrics, fit_jump_envelope, tracking_error_m

DT = 0.1
OFFSET = np.array([1.0, 0.0, 0.0])
NAN3 = np.full(3, math.nan)


def tick(
    t: float,
    mode: Mode,
    *,
    err_m: float = 0.0,
    p_pursuer: Sequence[float] = (0.0, 0.0, -1.5),
    true_target: bool = True,
    offset: np.ndarray = OFFSET,
    frames: int = 2,
    frames_detected: int = 2,
) -> TickRecord:
    """A tick whose tracking error is err_m (placed on the east axis, across the offset)."""
    pp = np.asarray(p_pursuer, dtype=float)
    target = pp + offset + np.array([0.0, err_m, 0.0])
    return TickRecord(
        t_s=t,
        mode=mode,
        detected=frames_detected > 0,
        p_pursuer_ned_m=pp,
        v_pursuer_ned_m_s=np.zeros(3),
        p_target_est_ned_m=NAN3 if true_target else target,
        v_target_est_ned_m_s=NAN3,
        v_cmd_ned_m_s=np.zeros(3),
        p_target_true_ned_m=target if true_target else NAN3,
        offset_ned_m=offset,
        frames=frames,
        frames_detected=frames_detected,
    )


Segment = tuple[Mode, int, Callable[[float], float]]


def run(segments: Sequence[Segment]) -> list[TickRecord]:
    """Consecutive segments (mode, ticks, V as a function of the time since the segment began)."""
    out: list[TickRecord] = []
    for mode, n, v_of_t in segments:
        for i in range(n):
            out.append(tick(len(out) * DT, mode, err_m=v_of_t(i * DT)))
    return out


def test_ae_is_a_time_mean_using_truth_else_the_estimate() -> None:
    ticks = [tick(i * DT, Mode.VISUAL, err_m=0.5) for i in range(10)]
    ticks += [tick((10 + i) * DT, Mode.VISUAL, err_m=1.5, true_target=False) for i in range(10)]
    m = compute_metrics(ticks)
    assert m.ae_m == pytest.approx(1.0)
    assert tracking_error_m(ticks[15]) == pytest.approx(1.5)
    # Uneven tick spacing: each tick stands for the time until the next one.
    # The last tick stands for the median period (0.1 s here).
    uneven = [tick(t, Mode.VISUAL, err_m=1.0 if t == 0.0 else 2.0) for t in (0.0, 0.3, 0.4, 0.5)]
    assert compute_metrics(uneven).ae_m == pytest.approx((0.3 * 1.0 + 3 * 0.1 * 2.0) / 0.6)


def test_ftv_counts_frames_not_ticks() -> None:
    ticks = [tick(i * DT, Mode.VISUAL, frames=2, frames_detected=2) for i in range(3)]
    ticks += [tick((3 + i) * DT, Mode.RECOVERY, frames=2, frames_detected=0) for i in range(5)]
    ticks += [tick(0.8, Mode.VISUAL, frames=4, frames_detected=1)]
    m = compute_metrics(ticks)
    assert m.ftv == pytest.approx(7 / 20)
    assert (m.frames, m.frames_detected) == (20, 7)


def test_switching_quantities_by_hand() -> None:
    """IDLE 2, VISUAL 10, RECOVERY 5, VISUAL 10, HOLD 7, VISUAL 10, RECOVERY 3 (run ends)."""
    modes = (
        [Mode.IDLE] * 2
        + [Mode.VISUAL] * 10
        + [Mode.RECOVERY] * 5
        + [Mode.VISUAL] * 10
        + [Mode.HOLD] * 7
        + [Mode.VISUAL] * 10
        + [Mode.RECOVERY] * 3
    )
    ticks = [tick(i * DT, m) for i, m in enumerate(modes)]
    m = compute_metrics(ticks)
    assert m.switches == 6
    assert m.loss_episodes == 3
    assert m.unrecovered_episodes == 1
    assert m.k_reacquisitions == 2
    assert m.t_visual_s == pytest.approx(3.0)
    assert m.tau_as_s == pytest.approx(3.0 / (2 - 1))
    assert m.time_to_reacquire_median_s == pytest.approx(0.6)
    assert m.time_to_reacquire_max_s == pytest.approx(0.7)
    assert m.duration_s == pytest.approx(len(modes) * DT)


def test_tau_as_is_infinite_without_two_reacquisitions() -> None:
    modes = [Mode.VISUAL] * 10 + [Mode.RECOVERY] * 5 + [Mode.VISUAL] * 10
    m = compute_metrics([tick(i * DT, md) for i, md in enumerate(modes)])
    assert m.k_reacquisitions == 1
    assert m.tau_as_s is None
    assert compute_metrics([tick(i * DT, Mode.VISUAL) for i in range(5)]).tau_as_s is None


def test_d_max_is_along_the_offset_direction_per_episode() -> None:
    ticks: list[TickRecord] = []

    def add(mode: Mode, n: int, step_ned: Sequence[float]) -> None:
        p = np.array(ticks[-1].p_pursuer_ned_m if ticks else (0.0, 0.0, -1.5))
        for _ in range(n):
            p = p + np.asarray(step_ned)
            ticks.append(tick(len(ticks) * DT, mode, p_pursuer=p))

    add(Mode.VISUAL, 5, (0.0, 0.05, 0.0))
    add(Mode.RECOVERY, 5, (-0.15, 0.0, 0.0))  # backs away: x goes 0, -0.15, ..., -0.6 -> 0.6
    add(Mode.VISUAL, 5, (0.1, 0.0, 0.0))
    add(Mode.HOLD, 4, (0.0, 0.3, 0.0))  # sideways only: nothing along the offset
    add(Mode.VISUAL, 5, (0.0, 0.0, 0.0))
    add(Mode.RECOVERY, 3, (0.2, 0.0, 0.0))  # 0, 0.2, 0.4 -> 0.4
    m = compute_metrics(ticks)
    assert m.d_max_m == pytest.approx(0.6)
    # With the offset pointing east the sideways hold is what counts: 3 x 0.3 m.
    east = [
        TickRecord(**{**{f: getattr(tk, f) for f in TickRecord.__slots__}, "offset_ned_m": np.array([0.0, 2.0, 0.0])})
        for tk in ticks
    ]
    assert compute_metrics(east).d_max_m == pytest.approx(0.9)


def test_lambda_is_fitted_from_the_decay_in_visual_mode() -> None:
    """V = V0 exp(-2 lambda t) in each visual segment with lambda = 0.8; a growing tail after the minimum and the
    recoveries are ignored."""
    lam = 0.8

    def decay(v0: float) -> Callable[[float], float]:
        return lambda t: v0 * math.exp(-2 * lam * t)

    def decay_then_grow(v0: float) -> Callable[[float], float]:
        return lambda t: v0 * math.exp(-2 * lam * min(t, 1.0)) * (1.0 + 3.0 * max(0.0, t - 1.0))

    ticks = run(
        [
            (Mode.VISUAL, 20, decay(1.0)),
            (Mode.RECOVERY, 5, lambda t: 2.0 + t),
            (Mode.VISUAL, 20, decay_then_grow(1.7)),
            (Mode.RECOVERY, 5, lambda t: 0.5),
            (Mode.VISUAL, 20, decay(0.9)),
        ]
    )
    m = compute_metrics(ticks)
    assert m.lambda_1_s == pytest.approx(lam, rel=1e-9)
    assert m.lambda_segments == 3


def test_jump_envelope_lp() -> None:
    # V_next = V_prev + 1 exactly: the tight envelope is mu = 1, c = 1.
    assert fit_jump_envelope([1.0, 2.0, 0.5], [2.0, 3.0, 1.5]) == pytest.approx((1.0, 1.0), abs=1e-7)
    # V_next = 3 V_prev exactly: mu = 3, c = 0.
    assert fit_jump_envelope([1.0, 2.0], [3.0, 6.0]) == pytest.approx((3.0, 0.0), abs=1e-7)
    # Shrinking jumps: mu is held at 1 and c at 0.
    assert fit_jump_envelope([2.0, 3.0], [1.0, 1.0]) == pytest.approx((1.0, 0.0), abs=1e-7)
    mu, c = fit_jump_envelope([0.3, 1.0, 2.5, 0.1], [1.2, 1.4, 3.5, 0.9]) or (math.nan, math.nan)
    assert all(vn <= mu * vp + c + 1e-7 for vp, vn in zip([0.3, 1.0, 2.5, 0.1], [1.2, 1.4, 3.5, 0.9], strict=True))
    assert fit_jump_envelope([], []) is None


def _exp_decay(v0: float, lam: float) -> Callable[[float], float]:
    return lambda t: v0 * math.exp(-2 * lam * t)


def _three_segment_run(lam: float, seg_ticks: int, jump: Callable[[float], float]) -> list[TickRecord]:
    """Three decaying visual segments; each starts at jump(V at the end of the previous one)."""
    segs: list[Segment] = []
    v0 = 1.0
    for i in range(3):
        segs.append((Mode.VISUAL, seg_ticks, _exp_decay(v0, lam)))
        if i < 2:
            segs.append((Mode.RECOVERY, 5, lambda t: 5.0))
            v0 = jump(v0 * math.exp(-2 * lam * (seg_ticks - 1) * DT))
    return run(segs)


def test_theorem_quantities_and_condition_hold() -> None:
    """lambda 0.8, jumps V + 1 (mu 1, c 1), tau_as = 6 s > ln(1.1) / 1.6 = 0.060 s."""
    m = compute_metrics(_three_segment_run(0.8, 20, lambda v: v + 1.0), delta=0.1)
    assert m.lambda_1_s == pytest.approx(0.8, rel=1e-9)
    assert (m.mu, m.c_m) == pytest.approx((1.0, 1.0), abs=1e-6)
    assert m.jump_pairs == 2
    assert m.tau_as_s == pytest.approx(6.0)
    assert m.theorem_bound_s == pytest.approx(math.log(1.1) / 1.6, rel=1e-6)
    assert m.theorem_holds is True


def test_theorem_condition_fails_for_slow_decay_and_large_jumps() -> None:
    """lambda 0.05, jumps x10 (mu 10, c 0), tau_as = 9 s < ln(10.1) / 0.1 = 23 s."""
    m = compute_metrics(_three_segment_run(0.05, 30, lambda v: 10.0 * v), delta=0.1)
    assert m.lambda_1_s == pytest.approx(0.05, rel=1e-9)
    assert (m.mu, m.c_m) == pytest.approx((10.0, 0.0), abs=1e-6)
    assert m.tau_as_s == pytest.approx(9.0)
    assert m.theorem_bound_s == pytest.approx(math.log(10.1) / 0.1, rel=1e-6)
    assert m.theorem_holds is False


def test_degenerate_runs_report_unknowns_as_none_and_serialise() -> None:
    empty = compute_metrics([])
    assert (empty.ae_m, empty.ftv, empty.tau_as_s, empty.lambda_1_s, empty.theorem_holds) == (None,) * 5
    never_seen = compute_metrics([tick(i * DT, Mode.IDLE, frames_detected=0) for i in range(10)])
    assert never_seen.ftv == 0.0 and never_seen.switches == 0 and never_seen.theorem_holds is None
    d = never_seen.to_dict()
    json.dumps(d, allow_nan=False)
    assert {"ae_m", "ftv", "tau_as_s", "d_max_m", "switches", "loss_episodes"} <= d.keys()
    with pytest.raises(ValueError, match="delta"):
        compute_metrics([], delta=0.0)


def test_geofence_violations_count_ticks_outside() -> None:
    fence = Geofence()
    ticks = [tick(i * DT, Mode.VISUAL, p_pursuer=(0.0, 0.0, -1.5)) for i in range(5)]
    ticks += [tick((5 + i) * DT, Mode.VISUAL, p_pursuer=(2.6, 0.0, -1.5)) for i in range(3)]
    assert compute_metrics(ticks, geofence=fence).geofence_violations == 3
    assert compute_metrics(ticks).geofence_violations is None


def test_vectorised_tracking_errors_equal_the_per_tick_definition() -> None:
    """compute_metrics computes V for all ticks at once; it must agree with tracking_error_m tick by tick, including
    ticks with only the estimate, with neither (NaN, left out of AE) and with a partly NaN truth."""
    from companion.evaluation.metrics import _tracking_errors_m

    ticks = [tick(i * DT, Mode.VISUAL, err_m=0.1 * i, true_target=i % 2 == 0) for i in range(6)]
    ticks.append(tick(0.6, Mode.RECOVERY, true_target=False))
    ticks[-1] = TickRecord(**{**{f: getattr(ticks[-1], f) for f in ticks[-1].__slots__}, "p_target_est_ned_m": NAN3})
    half = np.array([1.0, math.nan, -1.5])
    ticks.append(TickRecord(**{**{f: getattr(ticks[1], f) for f in ticks[1].__slots__}, "p_target_true_ned_m": half}))
    got = _tracking_errors_m(ticks)[0]
    want = np.array([tracking_error_m(tk) for tk in ticks])
    np.testing.assert_allclose(got, want, rtol=1e-12, equal_nan=True)
    assert math.isnan(got[6]) and math.isfinite(got[7])  # the estimate stands in for a partly NaN truth
    assert all(x.shape == (0,) for x in _tracking_errors_m([]))


def test_ae_splits_into_depth_along_the_offset_and_the_rest_across_it() -> None:
    """GIVEN a pursuer 0.3 m too far back along its offset (north) and 0.4 m off to the side, half the time each,
    with the offset turned east for the second flight
    WHEN the metrics are computed
    THEN the depth part is the mean error along the offset's direction, the across part the mean of the rest, and
    each tick's error is their Pythagorean sum, whatever the offset's direction."""
    for offset in (np.array([1.0, 0.0, 0.0]), np.array([0.0, 2.0, 0.0])):
        u = offset / np.linalg.norm(offset)
        side = np.cross(u, [0.0, 0.0, 1.0])
        ticks = []
        for i in range(10):
            e = 0.3 * u if i < 5 else 0.4 * side
            tk = tick(i * DT, Mode.VISUAL, offset=offset)
            ticks.append(replace(tk, p_target_true_ned_m=tk.p_pursuer_ned_m + offset + e))
        m = compute_metrics(ticks)
        assert m.ae_depth_m == pytest.approx(0.15)
        assert m.ae_across_m == pytest.approx(0.2)
        assert m.ae_m == pytest.approx(0.35)
    both = [tick(i * DT, Mode.VISUAL, err_m=0.4) for i in range(4)]
    both = [replace(tk, p_target_true_ned_m=tk.p_target_true_ned_m + np.array([0.3, 0.0, 0.0])) for tk in both]
    m = compute_metrics(both)
    assert (m.ae_depth_m, m.ae_across_m, m.ae_m) == pytest.approx((0.3, 0.4, 0.5))
