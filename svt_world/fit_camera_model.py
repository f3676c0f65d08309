"""Fit the geometric camera's model to what the rendered camera + the real observer show.

    python -m svt_world.fit_camera_model [--frames N] [--seed S]

Renders frames over ranges, positions across the image, marker tilts and motion blur, runs MarkerObserver (full
frame, one thread) on each, fits `DetectionModel` (detection probability, corner bias and corner noise) and prints
it as a constructor to paste into `svt_world/camera.py` (FITTED_MODEL), then a side-by-side check of the
geometric camera against the rendered one on a second, independent set of frames, and the per-frame costs.
docs/camera-model.md records a run.
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
import time
from dataclasses import dataclass, fields

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.core.geometry import CameraModel, Pose, default_camera
from companion.core.observer import MarkerObserver
from companion.core.params import MarkerParams
from svt_world.camera import (
    CameraSimParams,
    DetectionModel,
    ExposureMotion,
    GeometricCamera,
    RenderedCamera,
)

__all__ = ["Frame", "Samples", "compare", "fit_model", "main", "sample_frames"]

F64 = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Frame:
    """One synthetic viewing situation: mid-exposure pose, target, marker normal and motion."""

    pose: Pose
    p_target_ned_m: F64
    normal_ned: F64
    motion: ExposureMotion


@dataclass(frozen=True)
class Samples:
    """Per-frame results of rendered camera + observer, for frames where the marker is geometrically visible."""

    side_px: F64
    blur_px: F64
    range_m: F64
    detected: NDArray[np.bool_]
    radial_err_px: F64  # mean signed radial corner error (negative: inwards), NaN if not detected
    corner_rms_px: F64  # rms corner error after removing the radial mean, NaN if not detected
    range_err_m: F64  # |p_cam| - true range, NaN if not detected
    n_rendered: int
    n_invisible_detected: int  # frames the geometric test calls invisible where the observer found the marker
    render_s: F64
    detect_s: F64
    frames: tuple[Frame, ...]  # the visible frames, in the order of the arrays


def random_frame(rng: np.random.Generator, camera: CameraModel, params: CameraSimParams) -> Frame:
    """A pursuer looking roughly north with a little tilt; the marker at a random pixel and depth, facing it."""
    z = float(rng.uniform(0.5, 4.5))
    roll, pitch, yaw = rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15), rng.uniform(-0.2, 0.2)
    north = float(rng.uniform(-2.3, max(-2.2, params.wall_north_m - 0.3 - z)))
    pose = Pose.from_euler(np.array([north, rng.uniform(-1.0, 1.0), -rng.uniform(0.8, 2.2)]), roll, pitch, yaw)
    u = rng.uniform(-0.05, 1.05) * camera.width_px
    v = rng.uniform(-0.05, 1.05) * camera.height_px
    ray = np.array([(u - camera.cx_px) / camera.fx_px, (v - camera.cy_px) / camera.fy_px, 1.0])
    p_t = camera.cam_to_ned(ray * z, pose)
    a, b = rng.uniform(-0.4, 0.4), rng.uniform(-0.25, 0.25)
    normal = np.array([-math.cos(a) * math.cos(b), -math.sin(a) * math.cos(b), math.sin(b)])
    blur = 14.0 * float(rng.random()) ** 2 if rng.random() < 0.7 else 0.0  # most frames blur a few px at most
    th = rng.uniform(0, 2 * math.pi)
    exposure = max(params.exposure_s, 1e-4)
    v_cam = np.array([math.cos(th), math.sin(th), 0.0]) * blur * z / (camera.fx_px * exposure)
    motion = ExposureMotion(v_target_ned_m_s=camera.R_ned_cam(pose) @ v_cam)
    return Frame(pose, p_t, normal, motion)


def sample_frames(
    n: int, rng: np.random.Generator, camera: CameraModel, marker: MarkerParams, params: CameraSimParams
) -> Samples:
    cv2.setNumThreads(1)
    rendered = RenderedCamera(camera, marker, params, rng)
    geo = GeometricCamera(camera, marker, params, rng)
    obs = MarkerObserver(camera, marker, use_roi=False)
    cols: dict[str, list[float]] = {k: [] for k in ("side", "blur", "range", "det", "rad", "rms", "rerr")}
    t_render, t_detect = [], []
    n_invisible_detected = 0
    kept: list[Frame] = []
    for _ in range(n):
        fr = random_frame(rng, camera, params)
        t0 = time.perf_counter()
        img = rendered.render(fr.pose, fr.p_target_ned_m, marker_normal_ned=fr.normal_ned, motion=fr.motion)
        t1 = time.perf_counter()
        det = obs.detect(img, None)
        t2 = time.perf_counter()
        t_render.append(t1 - t0)
        t_detect.append(t2 - t1)
        uv = geo.visible_corners(fr.pose, fr.p_target_ned_m, fr.normal_ned)
        if uv is None:
            n_invisible_detected += det is not None
            continue
        d = np.diff(np.vstack([uv, uv[:1]]), axis=0)
        side = float(np.mean(np.hypot(d[:, 0], d[:, 1])))
        blur = float(np.hypot(*rendered.blur_px(fr.pose, fr.p_target_ned_m, fr.motion)))
        true_range = float(np.linalg.norm(camera.ned_to_cam(fr.p_target_ned_m, fr.pose)))
        kept.append(fr)
        cols["side"].append(side)
        cols["blur"].append(blur)
        cols["range"].append(true_range)
        cols["det"].append(det is not None)
        if det is None:
            cols["rad"].append(math.nan)
            cols["rms"].append(math.nan)
            cols["rerr"].append(math.nan)
            continue
        out = uv - uv.mean(axis=0)
        out /= np.hypot(out[:, 0], out[:, 1])[:, None]
        e = det.corners_px - uv
        rad = float(np.mean(np.sum(e * out, axis=1)))
        resid = e - rad * out
        cols["rad"].append(rad)
        cols["rms"].append(float(np.sqrt(np.mean(resid**2))))
        cols["rerr"].append(float(np.linalg.norm(det.p_cam_m)) - true_range)
    a = {k: np.asarray(v, dtype=float) for k, v in cols.items()}
    return Samples(
        a["side"],
        a["blur"],
        a["range"],
        a["det"].astype(bool),
        a["rad"],
        a["rms"],
        a["rerr"],
        n,
        int(n_invisible_detected),
        np.asarray(t_render),
        np.asarray(t_detect),
        tuple(kept),
    )


def _logistic_fit(X: F64, y: F64, ridge: float = 1e-3, iters: int = 50) -> F64:
    """Logistic regression by Newton's method (IRLS), a small ridge on all but the intercept."""
    b = np.zeros(X.shape[1])
    reg = np.full(X.shape[1], ridge)
    reg[0] = 0.0
    for _ in range(iters):
        p = 1.0 / (1.0 + np.exp(-np.clip(X @ b, -50.0, 50.0)))
        grad = X.T @ (p - y) + reg * b
        H = (X * (p * (1.0 - p))[:, None]).T @ X + np.diag(reg) + 1e-9 * np.eye(X.shape[1])
        step = np.linalg.solve(H, grad)
        b = b - step
        if float(np.max(np.abs(step))) < 1e-8:
            break
    return b


def fit_model(s: Samples) -> DetectionModel:
    """Logistic regression for detection; least squares for corner bias and noise."""
    m = s.side_px / 6.0
    bm = s.blur_px / m
    X = np.column_stack([np.ones_like(m), np.log(s.side_px), bm, bm * bm])
    y = s.detected.astype(float)

    b = _logistic_fit(X, y)
    det = s.detected
    min_side = float(np.min(s.side_px[det])) * 0.95 if np.any(det) else 10.0
    A = np.column_stack([np.ones(int(det.sum())), 1.0 / m[det], s.blur_px[det]])
    r = np.linalg.lstsq(A, s.radial_err_px[det], rcond=None)[0]
    # Corner noise: the radial scatter around the bias model joins the tangential residual (both perturb PnP).
    rad_resid = s.radial_err_px[det] - A @ r
    sig = np.sqrt(s.corner_rms_px[det] ** 2 + rad_resid**2)
    sc = np.linalg.lstsq(np.column_stack([np.ones(int(det.sum())), s.blur_px[det], 1.0 / m[det]]), sig, rcond=None)[0]
    # Position: relative range error against the corner model's prediction (see DetectionModel).
    part = DetectionModel(r0_px=float(r[0]), r1_px2=float(r[1]), r2=float(r[2]), s0_px=float(sc[0]),
                          s1=float(sc[1]), s2_px2=float(sc[2]))  # fmt: skip
    side_d, blur_d = s.side_px[det], s.blur_px[det]
    bias = np.array([part.corner_bias_px(a, b) for a, b in zip(side_d, blur_d, strict=True)])
    sigma = np.array([part.corner_sigma_px(a, b) for a, b in zip(side_d, blur_d, strict=True)])
    e_rel = s.range_err_m[det] / s.range_m[det]
    x = -math.sqrt(2.0) * bias / side_d
    kb = float(x @ e_rel / (x @ x)) if float(x @ x) > 0 else 1.0
    # Robust scale (MAD): a few pose flips and corner slips give metre-sized outliers that would swamp an rms.
    resid = (e_rel - kb * x) * side_d / np.maximum(sigma, 0.05)
    kn = float(1.4826 * np.median(np.abs(resid - np.median(resid))))
    return DetectionModel(
        b0=float(b[0]),
        b1=float(b[1]),
        b2=float(b[2]),
        b3=float(b[3]),
        r0_px=float(r[0]),
        r1_px2=float(r[1]),
        r2=float(r[2]),
        s0_px=float(sc[0]),
        s1=float(sc[1]),
        s2_px2=float(sc[2]),
        kb=kb,
        kn=kn,
        min_side_px=min_side,
    )


@dataclass(frozen=True)
class BinRow:
    label: str
    n: int
    rate_rendered: float
    rate_model: float
    range_err_rendered_m: float  # median |error|
    range_err_model_m: float  # median |error|
    range_rms_rendered_m: float
    range_rms_model_m: float


def compare(
    model: DetectionModel,
    s: Samples,
    rng: np.random.Generator,
    camera: CameraModel,
    marker: MarkerParams,
    params: CameraSimParams,
    by: str = "range",
) -> list[BinRow]:
    """Rendered vs geometric on the same frames, binned by range (m) or blur (px): detection rate (the model's
    mean probability) and range error, median |error| and rms (the geometric camera's draws)."""
    edges = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.6) if by == "range" else (0.0, 0.5, 2, 4, 6, 8, 10, 12, 14.5)
    key = s.range_m if by == "range" else s.blur_px
    geo = GeometricCamera(camera, marker, params, rng, model=model)
    rows = []
    for lo, hi in itertools.pairwise(edges):
        idx = np.flatnonzero((key >= lo) & (key < hi))
        if idx.size == 0:
            continue
        p = [model.p_detect(float(s.side_px[i]), float(s.blur_px[i])) for i in idx]
        errs = []
        for i in idx:
            fr = s.frames[i]
            d = geo.measure(fr.pose, fr.p_target_ned_m, marker_normal_ned=fr.normal_ned, motion=fr.motion)
            if d is not None:
                errs.append(float(np.linalg.norm(d.p_cam_m)) - float(s.range_m[i]))
        rerr_r = s.range_err_m[idx][s.detected[idx]]
        rows.append(
            BinRow(
                f"{lo:g}-{hi:g}",
                int(idx.size),
                float(np.mean(s.detected[idx])),
                float(np.mean(p)),
                float(np.median(np.abs(rerr_r))) if rerr_r.size else math.nan,
                float(np.median(np.abs(errs))) if errs else math.nan,
                float(np.sqrt(np.mean(rerr_r**2))) if rerr_r.size else math.nan,
                float(np.sqrt(np.mean(np.square(errs)))) if errs else math.nan,
            )
        )
    return rows


def _print_rows(title: str, rows: list[BinRow]) -> None:
    print(f"\n{title}")
    print(
        "| bin | frames | detected: rendered | model | median range error: rendered | model | rms: rendered | model |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r.label} | {r.n} | {r.rate_rendered:.2f} | {r.rate_model:.2f} | "
            f"{1e3 * r.range_err_rendered_m:.1f} mm | {1e3 * r.range_err_model_m:.1f} mm | "
            f"{1e3 * r.range_rms_rendered_m:.0f} mm | {1e3 * r.range_rms_model_m:.0f} mm |"
        )


def _roi_costs(n: int, rng: np.random.Generator, camera: CameraModel, marker: MarkerParams) -> dict[str, F64]:
    """Render, ROI detect and full detect costs on the same frames (ROI from the true position, 5 cm sigma).

    "roi" is every frame, including those where the marker is out of view or missed and the full frame is searched
    after the ROI; "roi (hit)" only the frames where the ROI found it.
    """
    params = CameraSimParams()
    rendered = RenderedCamera(camera, marker, params, rng)
    full = MarkerObserver(camera, marker, use_roi=False)
    roi_obs = MarkerObserver(camera, marker, use_roi=True)
    t: dict[str, list[float]] = {"render": [], "roi": [], "roi (hit)": [], "full": []}
    for _ in range(n):
        fr = random_frame(rng, camera, params)
        t0 = time.perf_counter()
        img = rendered.render(fr.pose, fr.p_target_ned_m, marker_normal_ned=fr.normal_ned)
        t1 = time.perf_counter()
        roi = roi_obs.roi_from_prediction(fr.p_target_ned_m, 0.05, fr.pose)
        hits = roi_obs.stats.roi_hits
        roi_obs.detect(img, roi)
        t2 = time.perf_counter()
        if roi_obs.stats.roi_hits > hits:
            t["roi (hit)"].append(t2 - t1)
        full.detect(img, None)
        t3 = time.perf_counter()
        t["render"].append(t1 - t0)
        t["roi"].append(t2 - t1)
        t["full"].append(t3 - t2)
    return {k: 1e3 * np.asarray(v) for k, v in t.items()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m svt_world.fit_camera_model", description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=2000, help="frames for the fit (and as many again for the check)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--costs-only", action="store_true", help="only measure the per-frame costs (one thread)")
    args = ap.parse_args(argv)
    if args.frames < 50:
        print("fit_camera_model: --frames must be at least 50", file=sys.stderr)
        return 2
    cv2.setNumThreads(1)
    camera, marker, params = default_camera(), MarkerParams(), CameraSimParams()
    if args.costs_only:
        _print_costs(args.frames, args.seed, camera, marker, params)
        return 0
    t0 = time.perf_counter()
    fit_set = sample_frames(args.frames, np.random.default_rng(args.seed), camera, marker, params)
    model = fit_model(fit_set)
    check_set = sample_frames(args.frames, np.random.default_rng(args.seed + 1000), camera, marker, params)
    print(f"# {args.frames} + {args.frames} frames, seed {args.seed}, {time.perf_counter() - t0:.0f} s")
    print("FITTED_MODEL = DetectionModel(")
    for f in fields(model):
        print(f"    {f.name}={getattr(model, f.name):.4g},")
    print(")")
    print(
        f"\nvisible frames: {fit_set.side_px.size} of {fit_set.n_rendered} (fit), "
        f"{check_set.side_px.size} of {check_set.n_rendered} (check); detected although judged out of view: "
        f"{fit_set.n_invisible_detected + check_set.n_invisible_detected}"
    )
    rng = np.random.default_rng(args.seed + 2000)
    _print_rows("Check set, by range (m):", compare(model, check_set, rng, camera, marker, params, "range"))
    _print_rows("Check set, by blur (px):", compare(model, check_set, rng, camera, marker, params, "blur"))
    _print_costs(min(400, args.frames), args.seed, camera, marker, params)
    return 0


def _print_costs(n: int, seed: int, camera: CameraModel, marker: MarkerParams, params: CameraSimParams) -> None:
    costs = _roi_costs(n, np.random.default_rng(seed + 3000), camera, marker)
    print(f"\nPer-frame cost over {n} random frames, one thread, ms (median / p99):")
    for k, v in costs.items():
        print(f"  {k:9s} {np.median(v):.2f} / {np.percentile(v, 99):.2f}")
    geo = GeometricCamera(camera, marker, params, np.random.default_rng(0))
    rng = np.random.default_rng(seed + 4000)
    frames = [random_frame(rng, camera, params) for _ in range(2000)]
    pose, p_t = Pose.from_euler(np.array([0.5, 0.0, -1.5]), 0.02, -0.03, 0.0), np.array([1.5, 0.0, -1.5])
    motion = ExposureMotion(np.array([0.1, 0.4, 0.0]), np.array([0.05, 0.1, 0.0]), np.array([0.0, 0.5, 0.1]))
    best = math.inf
    for _ in range(5):
        t1 = time.perf_counter()
        for _ in range(2000):
            geo.measure(pose, p_t, motion=motion)
        best = min(best, (time.perf_counter() - t1) / 2000)
    t1 = time.perf_counter()
    for fr in frames:
        geo.measure(fr.pose, fr.p_target_ned_m, marker_normal_ned=fr.normal_ned, motion=fr.motion)
    mixed = (time.perf_counter() - t1) / len(frames)
    print(f"  geometric {1e6 * best:.0f} us (marker in view, best of 5 x 2000), {1e6 * mixed:.0f} us (random frames)")


if __name__ == "__main__":
    sys.exit(main())
