"""Textures for the rendered camera: a cluttered room wall and the target's back with its ArUco marker.

Generated once from a seeded numpy Generator, as image pyramids (mip levels) so that the per-frame warp samples a
level close to the image's own resolution instead of aliasing a far too fine texture.

The wall is deliberately busy: a real room seen by the pursuer (the paper's motion-capture lab) has posters, cables,
shelves, door frames, a calibration board, other fiducials and text. All of these give detectMarkers candidate quads
to reject, which is what makes a full-frame search cost ~5-6 ms here; on a flat grey image it costs ~0.5 ms and
any timing or detection rate measured on it means nothing (see shared/reference/vision-and-libs.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["TargetTexture", "WallTexture", "make_target_texture", "make_wall_texture"]

U8 = NDArray[np.uint8]

_WORDS = ("EXIT", "LAB 3", "CAUTION", "NO ENTRY", "FIRE", "MOCAP", "B-12", "42", "SVT", "ROOM 210", "QR", "UAV")


@dataclass(frozen=True)
class WallTexture:
    """A planar texture: levels[k] has `px_per_m / 2**k` pixels a metre; pixel (0, 0) sits at (east0_m, down0_m)."""

    levels: tuple[U8, ...]
    px_per_m: float
    east0_m: float
    down0_m: float


@dataclass(frozen=True)
class TargetTexture:
    """The target's back: a dark body with a white quiet zone around the marker.

    levels[k] has `module_px / 2**k` pixels per marker module (pyrDown: level-k pixel j sits on level-0 pixel 2**k j);
    the marker centre is at the texture centre.
    """

    levels: tuple[U8, ...]
    module_px: int
    marker_modules: int  # the marker's side in modules (bits + 2 border modules)


def _pyramid(img: U8, n: int) -> tuple[U8, ...]:
    out = [img]
    for _ in range(n - 1):
        out.append(np.asarray(cv2.pyrDown(out[-1]), dtype=np.uint8))
    return tuple(out)


def _rand_aruco(rng: np.random.Generator, dictionary_id: int, n_ids: int, exclude_id: int | None, side_px: int) -> U8:
    d = cv2.aruco.getPredefinedDictionary(dictionary_id)
    while True:
        i = int(rng.integers(0, n_ids))
        if i != exclude_id:
            break
    m = cv2.aruco.generateImageMarker(d, i, side_px)
    pad = max(2, side_px // 6)
    return np.asarray(cv2.copyMakeBorder(m, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255), dtype=np.uint8)


def _paste(dst: U8, patch: U8, x: int, y: int) -> None:
    h, w = patch.shape
    H, W = dst.shape
    x0, y0, x1, y1 = max(0, x), max(0, y), min(W, x + w), min(H, y + h)
    if x1 > x0 and y1 > y0:
        dst[y0:y1, x0:x1] = patch[y0 - y : y1 - y, x0 - x : x1 - x]


def make_wall_texture(
    rng: np.random.Generator,
    *,
    marker_dictionary_id: int,
    marker_id: int,
    width_m: float = 14.0,
    height_m: float = 9.0,
    east0_m: float = -7.0,
    down0_m: float = -6.0,
    px_per_m: float = 160.0,
    clutter_per_m2: float = 5.0,
) -> WallTexture:
    """A room wall with clutter, as a pyramid of 4 levels. Other ids of the target's dictionary are on it too."""
    W, H = int(width_m * px_per_m), int(height_m * px_per_m)
    # Plaster: low-frequency shading plus fine grain.
    low = rng.normal(0.0, 1.0, (max(2, H // 64), max(2, W // 64))).astype(np.float32)
    low = np.asarray(cv2.resize(low, (W, H), interpolation=cv2.INTER_CUBIC), dtype=np.float32)
    grain = cv2.GaussianBlur(rng.normal(0.0, 1.0, (H, W)).astype(np.float32), (0, 0), 1.5)
    img_f = 135.0 + 18.0 * low + 10.0 * grain
    img = np.clip(img_f, 0, 255).astype(np.uint8)
    n_items = int(clutter_per_m2 * width_m * height_m)
    ppm = px_per_m
    for _ in range(n_items):
        kind = rng.integers(0, 10)
        x, y = int(rng.integers(0, W)), int(rng.integers(0, H))
        shade = int(rng.integers(0, 256))
        if kind == 0:  # poster / door / window: a filled rectangle with a frame
            w, h = int(rng.uniform(0.2, 1.0) * ppm), int(rng.uniform(0.2, 1.2) * ppm)
            cv2.rectangle(img, (x, y), (x + w, y + h), shade, -1)
            cv2.rectangle(img, (x, y), (x + w, y + h), int(rng.integers(0, 256)), int(rng.integers(2, 8)))
        elif kind == 1:  # cables, shelf edges, door frames
            x2, y2 = x + int(rng.normal(0, 1.0) * ppm), y + int(rng.normal(0, 1.0) * ppm)
            cv2.line(img, (x, y), (x2, y2), shade, int(rng.integers(1, 6)), cv2.LINE_AA)
        elif kind == 2:  # round things: clocks, lamps, plugs
            cv2.circle(img, (x, y), int(rng.uniform(0.02, 0.25) * ppm), shade, int(rng.choice([-1, 2, 4])))
        elif kind == 3:  # signs and labels
            word = _WORDS[int(rng.integers(0, len(_WORDS)))]
            scale = float(rng.uniform(0.6, 2.5))
            cv2.putText(img, word, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, shade, int(rng.integers(1, 5)))
        elif kind == 4:  # other fiducials of the same dictionary: detected, decoded, and must be ignored
            side = int(rng.uniform(0.08, 0.25) * ppm)
            _paste(img, _rand_aruco(rng, marker_dictionary_id, 50, marker_id, side), x, y)
        elif kind == 5:  # fiducials of another family: candidates that fail decoding
            side = int(rng.uniform(0.08, 0.25) * ppm)
            _paste(img, _rand_aruco(rng, cv2.aruco.DICT_6X6_250, 250, None, side), x, y)
        elif kind == 6:  # checkerboard patches (calibration boards, floor tiles)
            sq = int(rng.uniform(0.02, 0.06) * ppm)
            nx, ny = int(rng.integers(3, 9)), int(rng.integers(3, 7))
            board = ((np.add.outer(np.arange(ny * sq) // sq, np.arange(nx * sq) // sq) % 2) * 255).astype(np.uint8)
            _paste(img, board, x, y)
        elif kind == 7:  # dark squares with light borders: quads that look like markers
            side = int(rng.uniform(0.04, 0.2) * ppm)
            cv2.rectangle(img, (x - 3, y - 3), (x + side + 3, y + side + 3), 230, -1)
            cv2.rectangle(img, (x, y), (x + side, y + side), int(rng.integers(0, 60)), -1)
            for _ in range(int(rng.integers(0, 4))):
                s2 = max(2, side // 5)
                xx, yy = x + int(rng.integers(0, max(1, side - s2))), y + int(rng.integers(0, max(1, side - s2)))
                cv2.rectangle(img, (xx, yy), (xx + s2, yy + s2), 230, -1)
        elif kind == 8:  # rotated boxes
            rect = ((x, y), (rng.uniform(0.05, 0.5) * ppm, rng.uniform(0.05, 0.5) * ppm), rng.uniform(0, 180))
            pts = cv2.boxPoints(rect).astype(np.int32)
            cv2.fillPoly(img, [pts], shade)
        else:  # text-like blobs: rows of short dark dashes
            n = int(rng.integers(3, 12))
            h = max(2, int(rng.uniform(0.01, 0.03) * ppm))
            for k in range(n):
                w = int(rng.integers(h, 4 * h))
                cv2.rectangle(img, (x + k * 5 * h // 2, y), (x + k * 5 * h // 2 + w, y + h), shade // 3, -1)
    return WallTexture(_pyramid(img, 4), px_per_m, east0_m, down0_m)


def make_target_texture(
    dictionary_id: int,
    marker_id: int,
    *,
    module_px: int = 32,
    body_modules: tuple[int, int] = (14, 12),
    quiet_modules: int = 2,
    body_shade: int = 35,
    white: int = 235,
) -> TargetTexture:
    """The marker (4x4 bits + 1-module black border = 6 modules) in a white quiet zone on a dark body.

    `module_px` must be a power of two >= 8 so the pyramid stays exact. The marker size in metres is applied by the
    renderer; here the body is `body_modules` marker modules wide and high.
    """
    d = cv2.aruco.getPredefinedDictionary(dictionary_id)
    n_bits = d.markerSize
    marker_modules = n_bits + 2
    side = marker_modules * module_px
    m = cv2.aruco.generateImageMarker(d, marker_id, side, borderBits=1)
    # Printed black is not 0 and paper white is not 255: a real print under room light spans ~20..235.
    m = (20 + (m.astype(np.float32) / 255.0) * (white - 20)).astype(np.uint8)
    q = quiet_modules * module_px
    m = cv2.copyMakeBorder(m, q, q, q, q, cv2.BORDER_CONSTANT, value=white)
    bw, bh = body_modules[0] * module_px, body_modules[1] * module_px
    body = np.full((bh, bw), body_shade, dtype=np.uint8)
    y0, x0 = (bh - m.shape[0]) // 2, (bw - m.shape[1]) // 2
    body[y0 : y0 + m.shape[0], x0 : x0 + m.shape[1]] = m
    n_levels = max(1, int(np.log2(module_px)) - 1)  # down to 4 px a module
    return TargetTexture(_pyramid(body, n_levels), module_px, marker_modules)
