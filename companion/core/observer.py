"""ArUco marker detection and pose: image -> marker in the camera frame -> target position in NED.

Pure: OpenCV maths on an image passed in, no capture, no files, no clocks (the capture time comes in as an argument).

Detection runs in a region of interest (ROI) around where the caller predicts the marker, because a full-frame
`detectMarkers` on a cluttered 640x480 image costs ~6 ms on one thread here, more than half the 10 ms frame period at
100 fps. The ROI is searched first; if the marker is not found there the full frame is searched, and always when
there is no prediction. Corners found in the ROI are offset back to full-image pixels, so a Detection means the same
whichever way it was found.

`FullFrameSearch.BUDGETED` (the pipeline's policy, docs/perception.md) makes the full-frame search cheap: one
adaptive-threshold scale instead of three and no candidates under 16 px a side (~1/4 of the cost), then the full
detector again on a crop around what it found, so the corners are the ones a full-frame `detectMarkers` would give.
The full detector runs on the whole frame only after `full_search_interval` frames in a row without the marker, and
then once per that many frames while it stays lost.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.core.aruco import aruco_dictionary
from companion.core.geometry import CameraModel, DistortionModel, Pose
from companion.core.params import MarkerParams
from companion.core.types import Detection, TargetObservation

__all__ = [
    "ROI_SIGMAS",
    "FullFrameSearch",
    "MarkerObserver",
    "ObserverStats",
    "Roi",
    "marker_object_points",
    "observation",
    "roi_from_prediction",
]

F64 = NDArray[np.float64]
U8 = NDArray[np.uint8]


def marker_object_points(size_m: float) -> F64:
    """The marker's corners TL, TR, BR, BL in its own frame (x right, y up, z out of the face), as IPPE_SQUARE wants."""
    h = size_m / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@dataclass(frozen=True, slots=True)
class Roi:
    """An axis-aligned search window in full-image pixels: centre (u, v) and half-sizes.

    `marker_side_px` is the predicted side of the marker (0 if unknown): a big marker is searched in a decimated crop
    and its corners refined at full resolution, which keeps the cost of a close marker's large window low.
    """

    u_px: float
    v_px: float
    half_w_px: float
    half_h_px: float
    marker_side_px: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.u_px) and math.isfinite(self.v_px)):
            raise ValueError(f"ROI centre must be finite, got ({self.u_px}, {self.v_px})")
        if not (self.half_w_px > 0 and self.half_h_px > 0):
            raise ValueError(f"ROI half-sizes must be > 0 px, got {self.half_w_px} x {self.half_h_px}")

    def clip(self, width_px: int, height_px: int) -> tuple[int, int, int, int] | None:
        """Integer bounds x0, y0, x1, y1 (exclusive) clipped to the image, or None if nothing of it is left."""
        x0 = max(0, math.floor(self.u_px - self.half_w_px))
        y0 = max(0, math.floor(self.v_px - self.half_h_px))
        x1 = min(width_px, math.ceil(self.u_px + self.half_w_px) + 1)
        y1 = min(height_px, math.ceil(self.v_px + self.half_h_px) + 1)
        if x1 - x0 < 8 or y1 - y0 < 8:
            return None
        return x0, y0, x1, y1

    @property
    def decimation(self) -> int:
        """Integer downscale for the search: the marker keeps >= ~32 px a side (5 px a module) after it."""
        return int(min(4, max(1, self.marker_side_px // _DECIMATE_SIDE_PX)))


_DECIMATE_SIDE_PX = 32.0
# The filter's prediction lags a hard-turning target by up to ~5 of its own sigmas (Ellip at x2.5: centre error
# median 2.2 sigma, p99 4.9); 3 sigma plus the margin covers all but reacquisitions, a window of ~4 % of the frame.
ROI_SIGMAS = 3.0
_ROI_TWO_SCALE_MIN_SIDE_PX = 32.0
_FAST_MIN_SIDE_PX = 16.0  # the cheap search's smallest marker: 0.16 m at ~4.5 m with the reference camera
_FAST_INSTEAD_OF_ROI_AREA = 0.2  # of the frame: above it, BUDGETED searches the whole frame the cheap way instead
_LOST_AFTER_MISSES = 3  # frames in a row without the marker after which BUDGETED counts it lost
_LOST_ROI_AREA = 0.05  # the largest window around the prediction still searched once the marker is lost
_BAND_OVERLAP_PX = 64
_TRACK_FRAMES = 10  # frames after the last sighting during which its neighbourhood is searched
_TRACK_GROWTH_PX = 12.0  # ... grown by this much per frame since (a marker moves a few px a frame in the image)
_TRACK_MAX_AREA = 0.1  # of the frame: the window's cost stays under a third of the cheap whole-frame search
_CROP_MARGIN_PX = 24  # around a found marker: beyond the largest threshold window (23 px) and the border rule


class FullFrameSearch(enum.Enum):
    """What the observer does when there is no ROI or the marker is not in it."""

    FULL = "full"  # search the full frame at full resolution (~5-6 ms on a cluttered 640x480 frame, one thread)
    COARSE = "coarse"  # only at half resolution (~1/4 of the cost; a marker under ~30 px a side, ~2.4 m, is missed)
    COARSE_THEN_FULL = "coarse_then_full"  # half resolution first, the full frame if that finds nothing
    # One threshold scale at full resolution (~1/4 of the cost), the marker re-detected by the full detector on a
    # crop; the full detector on the whole frame only every `full_search_interval` frames while the marker is lost.
    BUDGETED = "budgeted"


@dataclass(slots=True)
class ObserverStats:
    """Counters over the observer's life (mutable on purpose: it is a tally)."""

    frames: int = 0
    detections: int = 0
    roi_hits: int = 0  # found inside the ROI, no full-frame search needed
    roi_misses: int = 0  # a ROI was given but the marker was not found in it
    full_frame_searches: int = 0
    coarse_searches: int = 0  # half-resolution full-frame searches (FullFrameSearch.COARSE*)
    fast_searches: int = 0  # one-scale full-frame searches (FullFrameSearch.BUDGETED)
    fast_hits: int = 0  # ... that found the marker
    track_hits: int = 0  # BUDGETED: found around where it was last seen after the ROI missed
    full_searches_skipped: int = 0  # frames where BUDGETED left the marker unfound rather than search in full
    other_ids_ignored: int = 0  # markers of the dictionary with another id


def roi_from_prediction(
    camera: CameraModel,
    marker: MarkerParams,
    p_target_ned_m: F64,
    sigma_m: float,
    pose: Pose,
    margin_px: float = 12.0,
    max_half_px: float = 200.0,
) -> Roi | None:
    """Project the predicted marker with its uncertainty into the image.

    The window covers the marker's half-diagonal plus `sigma_m` (the prediction's position uncertainty; the caller
    picks how many standard deviations) at the predicted depth, plus `margin_px`. None when the prediction is behind
    the camera, too close to mean anything, or the window would lie wholly outside the image (the caller then searches
    the full frame).
    """
    p_cam = camera.ned_to_cam(np.asarray(p_target_ned_m, dtype=float), pose)
    z = float(p_cam[2])
    if not (math.isfinite(z) and math.isfinite(sigma_m)) or z < 0.1:
        return None
    uv, _ = camera.project_cam(p_cam[None, :])
    u, v = float(uv[0, 0]), float(uv[0, 1])
    # The marker's half-diagonal, widened by the uncertainty; the nearest plausible depth makes it look biggest.
    z_near = max(0.1, z - sigma_m)
    r_m = marker.size_m * math.sqrt(0.5) + sigma_m
    half_w = min(max_half_px, camera.fx_px * r_m / z_near + margin_px)
    half_h = min(max_half_px, camera.fy_px * r_m / z_near + margin_px)
    if u + half_w < 0 or u - half_w > camera.width_px - 1 or v + half_h < 0 or v - half_h > camera.height_px - 1:
        return None
    return Roi(u, v, half_w, half_h, camera.fx_px * marker.size_m / z)


def observation(camera: CameraModel, t_capture_s: float, det: Detection, pose_at_capture: Pose) -> TargetObservation:
    """Camera-frame detection -> NED with the pursuer's pose at the frame's capture time."""
    p_cam = np.asarray(det.p_cam_m, dtype=np.float64)
    p_ned = camera.cam_to_ned(p_cam, pose_at_capture)
    return TargetObservation(t_capture_s, p_ned, math.sqrt(float(p_cam @ p_cam)), det)


class MarkerObserver:
    """Finds the configured marker in a grey image and turns it into a camera-frame position and an NED observation.

    One object per camera; `detect` and `observe` are its steps. `stats` counts what happened.
    """

    def __init__(
        self,
        camera: CameraModel,
        marker: MarkerParams,
        *,
        use_roi: bool = True,
        full_frame: FullFrameSearch = FullFrameSearch.FULL,
        full_search_interval: int = 100,
    ) -> None:
        if full_search_interval < 1:
            raise ValueError(f"full_search_interval must be >= 1 frame, got {full_search_interval}")
        self.camera = camera
        self.marker = marker
        self.use_roi = use_roi
        self.full_frame = full_frame
        self.full_search_interval = full_search_interval
        self.stats = ObserverStats()
        self._frames_unfound = 0  # BUDGETED: misses since the marker was last found or the frame searched in full
        self._misses = 0  # frames in a row without the marker
        self._last_corners: F64 | None = None
        dictionary = aruco_dictionary(marker.dictionary)
        params = cv2.aruco.DetectorParameters()
        # SUBPIX: ~3 mm at 1 m instead of corners ~0.55 px inside and a 2-6 % range bias (vision-and-libs.md).
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        # OpenCV's default SUBPIX window is 0.3 module (3x3 px beyond ~2 m), where a blurred corner pulls the
        # refined point inwards and the range reads long. 0.8 module still stays within the marker's one-module
        # black border and the quiet zone around it, and halves the range error on rendered frames
        # (1.1 / 9.9 / 20 mm at 1 / 2 / 3 m, from 2.9 / 17.8 / 44 mm, 0.5 px lens blur).
        params.relativeCornerRefinmentWinSize = 0.8
        params.cornerRefinementWinSize = 10
        # OpenCV groups candidates whose corners lie within 0.125 perimeter of each other and decodes one per group.
        # The marker's border and the edge of a 2-module white quiet zone are 0.06 perimeter apart, so the default
        # sometimes picks the quiet zone and loses the marker (seen in ~10 % of ROI crops); 0.05 keeps them apart.
        params.minMarkerDistanceRate = 0.05
        self._params = params
        self._detector = cv2.aruco.ArucoDetector(dictionary, params, cv2.aruco.RefineParameters())
        # The cheap search: the 3 px threshold window is what makes noise and clutter into thousands of contours;
        # 13 px alone still outlines markers of 16-100 px, and the 16 px floor drops the clutter's small squares.
        fast = cv2.aruco.DetectorParameters()
        fast.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE  # corners come from the full detector's re-run
        fast.minMarkerDistanceRate = params.minMarkerDistanceRate
        fast.adaptiveThreshWinSizeMin = fast.adaptiveThreshWinSizeMax = 13
        fast.minMarkerPerimeterRate = 4.0 * _FAST_MIN_SIDE_PX / max(camera.width_px, camera.height_px)
        self._fast_detector = cv2.aruco.ArucoDetector(dictionary, fast, cv2.aruco.RefineParameters())
        # BUDGETED's ROI search: the full detector without its 3 px threshold scale, which only a marker of a few px
        # a module needs; used when the predicted marker is >= 32 px a side. Half the cost of a ROI. Below that
        # (beyond ~2.3 m) OpenCV's 3x3 corner refinement lets the corners depend on the threshold scale that found
        # the contour (1.3-1.5 px apart on 3 of ~800 such frames), so far markers get the full detector.
        roi_p = cv2.aruco.DetectorParameters()
        roi_p.cornerRefinementMethod = params.cornerRefinementMethod
        roi_p.relativeCornerRefinmentWinSize = params.relativeCornerRefinmentWinSize
        roi_p.cornerRefinementWinSize = params.cornerRefinementWinSize
        roi_p.minMarkerDistanceRate = params.minMarkerDistanceRate
        roi_p.adaptiveThreshWinSizeMin = 13
        roi_p.adaptiveThreshWinSizeMax = params.adaptiveThreshWinSizeMax
        self._roi_detector = cv2.aruco.ArucoDetector(dictionary, roi_p, cv2.aruco.RefineParameters())
        self._obj_pts = marker_object_points(marker.size_m)
        self._marker_modules = dictionary.markerSize + 2
        self._K = camera.K
        self._dist = camera.dist_coeffs if camera.distortion_model is DistortionModel.PLUMB_BOB else np.zeros(5)
        self._fisheye = camera.distortion_model is DistortionModel.FISHEYE
        self._pinhole = not (self._fisheye or any(camera.dist))
        self._f_px = np.array([camera.fx_px, camera.fy_px])
        self._c_px = np.array([camera.cx_px, camera.cy_px])

    # --- detection ---------------------------------------------------------------------------------------------
    @property
    def detector(self) -> cv2.aruco.ArucoDetector:
        """The full detector (the reference: a full-frame `detectMarkers` with it is what every search must match)."""
        return self._detector

    def _search(
        self, image_gray: U8, x0: int, y0: int, *, fast: bool = False, detector: cv2.aruco.ArucoDetector | None = None
    ) -> F64 | None:
        """detectMarkers on image_gray (a crop whose top-left is (x0, y0)); the wanted marker's corners in full px."""
        det = detector if detector is not None else (self._fast_detector if fast else self._detector)
        corners, ids, _ = det.detectMarkers(image_gray)
        if ids is None or len(ids) == 0:
            return None
        found: F64 | None = None
        for c, i in zip(corners, ids.ravel(), strict=True):
            if int(i) == self.marker.marker_id and found is None:
                found = np.asarray(c, dtype=float).reshape(4, 2) + np.array([x0, y0], dtype=float)
            elif not fast:  # the fast search's ids are seen again by the full one or not at all
                self.stats.other_ids_ignored += 1
        return found

    def _search_fast(self, image_gray: U8, band: tuple[int, int] | None = None) -> F64 | None:
        """The one-scale search of the whole frame (or of rows band[0]:band[1]), then the full detector on a crop
        around the marker it found."""
        self.stats.fast_searches += 1
        h, w = image_gray.shape
        r0, r1 = band if band is not None else (0, h)
        rough = self._search(image_gray[r0:r1], 0, r0, fast=True)
        if rough is None:
            return None
        self.stats.fast_hits += 1
        side = float(np.max(np.linalg.norm(rough - np.roll(rough, 1, axis=0), axis=1)))
        m = max(_CROP_MARGIN_PX, 0.5 * side)
        x0, y0 = max(0, math.floor(rough[:, 0].min() - m)), max(0, math.floor(rough[:, 1].min() - m))
        x1, y1 = min(w, math.ceil(rough[:, 0].max() + m) + 1), min(h, math.ceil(rough[:, 1].max() + m) + 1)
        # Only the full detector's corners leave the observer (the one-scale ones are unrefined, ~0.5 px inside). A
        # crop is at least as permissive as the whole frame for it (its size limits are relative to the image).
        return self._search(image_gray[y0:y1, x0:x1], x0, y0)

    def _search_track(self, image_gray: U8) -> F64 | None:
        """A window around where the marker was last seen, grown with the frames since: the image-space track
        catches what a lagging prediction misses (a hard-turning target seen blurred at range, where the cheap
        search is weakest)."""
        last = self._last_corners
        if last is None or self._misses >= _TRACK_FRAMES:
            return None
        h, w = image_gray.shape
        side = float(np.max(np.linalg.norm(last - np.roll(last, 1, axis=0), axis=1)))
        m = side + _TRACK_GROWTH_PX * (self._misses + 1)
        x0, y0 = max(0, math.floor(last[:, 0].min() - m)), max(0, math.floor(last[:, 1].min() - m))
        x1, y1 = min(w, math.ceil(last[:, 0].max() + m) + 1), min(h, math.ceil(last[:, 1].max() + m) + 1)
        if x1 - x0 < 8 or y1 - y0 < 8 or (x1 - x0) * (y1 - y0) > _TRACK_MAX_AREA * w * h:
            return None
        det = self._roi_detector if side >= _ROI_TWO_SCALE_MIN_SIDE_PX else self._detector
        corners = self._search(image_gray[y0:y1, x0:x1], x0, y0, detector=det)
        if corners is None or not self._clear_of_edges(corners, (x0, y0, x1, y1), w, h):
            return None
        self.stats.track_hits += 1
        return corners

    def _search_budgeted(self, image_gray: U8) -> F64 | None:
        h = image_gray.shape[0]
        if self._misses < _LOST_AFTER_MISSES:
            found = self._search_fast(image_gray)
        else:
            # Lost: the top and the bottom band (each 0.63 of the frame, overlapping by 128 rows, more than a
            # marker this search finds at range) on alternate frames; a reappearing marker is found a frame later
            # at worst, and no lost frame pays for a whole-frame search.
            top = self._misses % 2 == 0
            found = self._search_fast(
                image_gray, (0, h // 2 + _BAND_OVERLAP_PX) if top else (h // 2 - _BAND_OVERLAP_PX, h)
            )
        if found is not None:
            return found
        self._frames_unfound += 1
        if self._frames_unfound < self.full_search_interval:
            self.stats.full_searches_skipped += 1
            return None
        self._frames_unfound = 0
        self.stats.full_frame_searches += 1
        return self._search(image_gray, 0, 0)

    def find_corners(self, image_gray: U8, roi: Roi | None) -> F64 | None:
        """The wanted marker's corners TL, TR, BR, BL in full-image pixels: ROI first, then the full frame (as
        `full_frame` says). Corners found at reduced resolution are refined at full resolution."""
        if image_gray.ndim != 2 or image_gray.dtype != np.uint8:
            raise ValueError(f"observer wants a 2-D uint8 grey image, got {image_gray.dtype} {image_gray.shape}")
        corners = self._find_corners(image_gray, roi)
        if corners is not None:
            self._frames_unfound = self._misses = 0
            self._last_corners = corners
        else:
            self._misses += 1
        return corners

    def _find_corners(self, image_gray: U8, roi: Roi | None) -> F64 | None:
        if roi is not None and self.use_roi:
            h, w = image_gray.shape
            bounds = roi.clip(w, h)
            if bounds is not None:
                x0, y0, x1, y1 = bounds
                # BUDGETED: a window over a fifth of the frame costs the full detector more than the one-scale
                # search of the whole frame does (unless the marker is big enough for the decimated search), and
                # once the marker is lost a wide window around a stale prediction is not worth its cost.
                limit = _LOST_ROI_AREA if self._misses >= _LOST_AFTER_MISSES else _FAST_INSTEAD_OF_ROI_AREA
                big = (x1 - x0) * (y1 - y0) > limit * w * h and roi.decimation == 1
                if (x1 - x0 < w or y1 - y0 < h) and not (big and self.full_frame is FullFrameSearch.BUDGETED):
                    if (
                        self.full_frame is FullFrameSearch.BUDGETED
                        and roi.decimation == 1
                        and roi.marker_side_px >= _ROI_TWO_SCALE_MIN_SIDE_PX
                    ):
                        corners = self._search(image_gray[y0:y1, x0:x1], x0, y0, detector=self._roi_detector)
                    else:
                        corners = self._search_roi(image_gray, bounds, roi.decimation)
                    if corners is not None and self._clear_of_edges(corners, bounds, w, h):
                        self.stats.roi_hits += 1
                        return corners
                    self.stats.roi_misses += 1
        if self.full_frame is FullFrameSearch.BUDGETED:
            tracked = self._search_track(image_gray)
            if tracked is not None:
                return tracked
            return self._search_budgeted(image_gray)
        if self.full_frame is not FullFrameSearch.FULL:
            self.stats.coarse_searches += 1
            h, w = image_gray.shape
            corners = self._search_roi(image_gray, (0, 0, w, h), 2)
            if corners is not None or self.full_frame is FullFrameSearch.COARSE:
                return corners
        self.stats.full_frame_searches += 1
        return self._search(image_gray, 0, 0)

    def _search_roi(self, image_gray: U8, bounds: tuple[int, int, int, int], f: int) -> F64 | None:
        x0, y0, x1, y1 = bounds
        if f <= 1:
            return self._search(image_gray[y0:y1, x0:x1], x0, y0)
        x1, y1 = x0 + f * ((x1 - x0) // f), y0 + f * ((y1 - y0) // f)
        small: U8 = np.asarray(
            cv2.resize(image_gray[y0:y1, x0:x1], ((x1 - x0) // f, (y1 - y0) // f), interpolation=cv2.INTER_AREA),
            dtype=np.uint8,
        )
        c = self._search(small, 0, 0)
        if c is None:
            return None
        # INTER_AREA: small pixel j covers full pixels f j .. f j + f - 1, centred on f j + (f - 1) / 2.
        c = c * f + np.array([x0 + (f - 1) / 2.0, y0 + (f - 1) / 2.0])
        side = float(np.mean(np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1)))
        # The window OpenCV's own SUBPIX refinement would use at this size: 0.3 module, at most 5 px.
        p = self._params
        module_px = side / (self._marker_modules)
        win = int(max(1, min(p.cornerRefinementWinSize, round(p.relativeCornerRefinmentWinSize * module_px))))
        crit = (cv2.TERM_CRITERIA_MAX_ITER | cv2.TERM_CRITERIA_EPS, p.cornerRefinementMaxIterations,
                p.cornerRefinementMinAccuracy)  # fmt: skip
        pts = np.ascontiguousarray(c, dtype=np.float32).reshape(4, 1, 2)
        # The decimated corners can be f / 2 px off: converge with a window that reaches, then finish with the
        # window the full-frame detector would have used, so both land on the same point.
        if win < f + 1:
            cv2.cornerSubPix(image_gray, pts, (f + 1, f + 1), (-1, -1), crit)
        cv2.cornerSubPix(image_gray, pts, (win, win), (-1, -1), crit)
        return pts.reshape(4, 2).astype(float)

    @staticmethod
    def _clear_of_edges(corners: F64, bounds: tuple[int, int, int, int], w: int, h: int) -> bool:
        """A marker touching a crop edge that is not the image edge may be cut: let the full frame decide."""
        x0, y0, x1, y1 = bounds
        pad = 2.0
        lo_u, hi_u = corners[:, 0].min(), corners[:, 0].max()
        lo_v, hi_v = corners[:, 1].min(), corners[:, 1].max()
        return not (
            (x0 > 0 and lo_u < x0 + pad)
            or (y0 > 0 and lo_v < y0 + pad)
            or (x1 < w and hi_u > x1 - 1 - pad)
            or (y1 < h and hi_v > y1 - 1 - pad)
        )

    def pose_from_corners(self, corners_px: F64) -> Detection | None:
        """IPPE_SQUARE pose of the marker from its four corners; None if PnP fails or gives a point behind."""
        corners = np.ascontiguousarray(corners_px, dtype=np.float64).reshape(4, 2)
        img_pts = corners.reshape(4, 1, 2)
        if self._fisheye:
            # Undistort to normalized coordinates first, then PnP with an identity camera.
            img_pts = np.asarray(cv2.fisheye.undistortPoints(img_pts, self._K, self.camera.dist_coeffs), dtype=float)
            K, dist = np.eye(3), np.zeros(5)
        else:
            K, dist = self._K, self._dist
        ok, rvec, tvec = cv2.solvePnP(self._obj_pts, img_pts, K, dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        if not ok:
            return None
        p_cam: F64 = np.asarray(tvec, dtype=np.float64).reshape(3)
        if not (p_cam[2] > 0 and math.isfinite(p_cam[0] + p_cam[1] + p_cam[2])):
            return None
        if not self._pinhole:
            proj, _ = cv2.projectPoints(self._obj_pts, rvec, tvec, K, dist)
            proj = proj.reshape(4, 2)
        else:  # pinhole: numpy is ~3x cheaper than projectPoints for four points
            R, _ = cv2.Rodrigues(rvec)
            q = self._obj_pts @ R.T + p_cam
            proj = q[:, :2] / q[:, 2:3] * self._f_px + self._c_px
        e = proj - (img_pts.reshape(4, 2) if self._fisheye else corners)
        err = math.sqrt(float(np.sum(e * e)) / 4.0)
        if self._fisheye:
            err *= self.camera.fx_px  # normalized -> approximately pixels
        return Detection(self.marker.marker_id, corners, p_cam, err)

    def detect(self, image_gray: U8, roi: Roi | None = None) -> Detection | None:
        """The configured marker in this image (camera frame), or None. Counts the frame."""
        self.stats.frames += 1
        corners = self.find_corners(image_gray, roi)
        if corners is None:
            return None
        det = self.pose_from_corners(corners)
        if det is not None:
            self.stats.detections += 1
        return det

    def to_observation(self, t_capture_s: float, det: Detection, pose_at_capture: Pose) -> TargetObservation:
        return observation(self.camera, t_capture_s, det, pose_at_capture)

    def observe(
        self, t_capture_s: float, image_gray: U8, pose_at_capture: Pose, roi: Roi | None = None
    ) -> TargetObservation | None:
        det = self.detect(image_gray, roi)
        if det is None:
            return None
        return self.to_observation(t_capture_s, det, pose_at_capture)

    def roi_from_prediction(
        self, p_target_ned_m: F64, sigma_m: float, pose: Pose, margin_px: float = 12.0, n_sigma: float = ROI_SIGMAS
    ) -> Roi | None:
        """`roi_from_prediction` with this observer's camera and marker; `sigma_m` is one standard deviation of the
        predicted position, the window spans `n_sigma` of them."""
        return roi_from_prediction(self.camera, self.marker, p_target_ned_m, n_sigma * sigma_m, pose, margin_px)
