"""Helpers for tests on synthetic reconstructions (tests/test_gcp_join.py,
tests/test_point_join.py): camera poses looking at a target, and the frame of their own
(scale, rotation about +Y, offset) a model is moved into, as the mapper returns fragments."""

from __future__ import annotations

import numpy as np
import pycolmap

from pipeline.mapping.georef import Similarity


def look_at(centre: np.ndarray, target: np.ndarray) -> pycolmap.Rigid3d:
    z = (target - centre) / np.linalg.norm(target - centre)
    x = np.cross([0.0, -1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in the world
    return pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ centre)


def frame(scale: float, angle: float, t) -> Similarity:
    c, s = np.cos(angle), np.sin(angle)
    return Similarity(scale, np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]), np.array(t, float))
