"""Point clouds sampled from a scene's true geometry (ground_truth/boxes.json).

Used to develop and test the floor plan on known geometry before (and besides) a
reconstructed cloud: points on the visible faces of every box, with noise and outliers.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

STRUCTURE = ("wall", "floor", "ceiling")


def load_boxes(path: str | Path) -> list[dict]:
    return json.loads(Path(path).read_text())


def sample_boxes(
    boxes: list[dict],
    n_points: int = 100_000,
    noise_m: float = 0.01,
    outlier_ratio: float = 0.01,
    room: tuple[float, float, float] | None = None,
    seed: int = 0,
) -> np.ndarray:
    """About `n_points` world points on the box faces, area-weighted.

    Faces hidden from a person inside the room are skipped (the outer faces of walls, the
    bottom of boxes standing on the floor), like a photographer's cloud. Outliers are
    uniform in the room's bounding box (or the boxes' when `room` is None)."""
    rng = np.random.default_rng(seed)
    faces = []  # (origin, u, v, area)
    lo_all = np.min([b["min"] for b in boxes], axis=0)
    hi_all = np.max([b["max"] for b in boxes], axis=0)
    for b in boxes:
        lo, hi = np.asarray(b["min"], float), np.asarray(b["max"], float)
        size = hi - lo
        for axis in range(3):
            a1, a2 = [k for k in range(3) if k != axis]
            for side, val in ((0, lo[axis]), (1, hi[axis])):
                if axis == 1 and side == 0 and lo[1] <= 0.01:
                    continue  # bottom face on the floor: never seen
                kind = b.get("kind")
                if kind == "wall" and axis == 1:
                    continue  # a wall's top and bottom are inside the ceiling and floor
                if (kind == "floor" and (axis != 1 or side == 0)) or (
                    kind == "ceiling" and (axis != 1 or side == 1)
                ):
                    continue  # only the floor's top and the ceiling's underside face the room
                if b.get("kind") == "wall" and (
                    val <= lo_all[axis] + 1e-6 or val >= hi_all[axis] - 1e-6
                ):
                    continue  # outside of the outer walls
                origin = lo.copy()
                origin[axis] = val
                u = np.zeros(3)
                u[a1] = size[a1]
                v = np.zeros(3)
                v[a2] = size[a2]
                area = size[a1] * size[a2]
                if area > 0:
                    faces.append((origin, u, v, area))
    areas = np.array([f[3] for f in faces])
    n_in = int(n_points * (1 - outlier_ratio))
    counts = rng.multinomial(n_in, areas / areas.sum())
    walls = [b for b in boxes if b.get("kind") == "wall"]
    pts = []
    for (o, u, v, _), c in zip(faces, counts, strict=True):
        if c:
            s, t = rng.random((2, c, 1))
            q = o + s * u + t * v
            if u[1] == 0 and v[1] == 0:
                # Floor and ceiling run under the walls: that part is never seen.
                inside = np.ones(len(q), bool)
                for w in walls:
                    inside &= ~(
                        (q[:, 0] > w["min"][0])
                        & (q[:, 0] < w["max"][0])
                        & (q[:, 2] > w["min"][2])
                        & (q[:, 2] < w["max"][2])
                    )
                q = q[inside]
            pts.append(q)
    pts = np.vstack(pts)
    pts = pts + rng.normal(0, noise_m, pts.shape)
    n_out = n_points - n_in
    if room is not None:
        lo_all, hi_all = np.zeros(3), np.asarray(room, float)
    outliers = lo_all + rng.random((n_out, 3)) * (hi_all - lo_all)
    return np.vstack([pts, outliers])
