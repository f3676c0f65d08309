"""The one reader of an ArUco dictionary's name (the config's marker, the calibration board, the simulated world)."""

from __future__ import annotations

import cv2

__all__ = ["aruco_dictionary", "aruco_dictionary_id"]


def aruco_dictionary_id(name: str) -> int:
    """OpenCV's id of a predefined ArUco dictionary by its name (DICT_5X5_100, ...); ValueError if there is none."""
    value = getattr(cv2.aruco, name, None) if name.startswith("DICT_") else None
    if not isinstance(value, int):
        raise ValueError(f"unknown ArUco dictionary {name!r} (e.g. DICT_4X4_50, DICT_5X5_100, DICT_6X6_250)")
    return value


def aruco_dictionary(name: str) -> cv2.aruco.Dictionary:
    """The predefined dictionary itself; its markers are ids 0 .. len(bytesList) - 1."""
    return cv2.aruco.getPredefinedDictionary(aruco_dictionary_id(name))
