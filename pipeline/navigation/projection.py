"""Projecting the route into a map photo, and drawing it as arrows.

Cameras follow COLMAP: `cam_from_world` maps world points into the camera frame (x right,
y down, z forward) and pixel (0.5, 0.5) is the centre of the top-left pixel. Supported
models: SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV.

A straight world segment is curved in a distorted photo, so segments are sampled densely
and each sample is projected. Samples behind the camera (clipped at a near plane) or
beyond the radius where the distortion polynomial stops being monotonic (there it folds
far-away points back into the frame) are dropped, and the polyline is split there.
"""

from __future__ import annotations

import io
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

NEAR_M = 0.1  # samples closer than this in front of the camera are not drawn


@dataclass(frozen=True)
class Camera:
    model: str
    width: int
    height: int
    params: tuple[float, ...]

    def __post_init__(self):
        need = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8}
        if self.model not in need:
            raise ValueError(f"camera model {self.model!r} is not supported ({sorted(need)})")
        if len(self.params) != need[self.model]:
            raise ValueError(
                f"{self.model} takes {need[self.model]} parameters, got {len(self.params)}"
            )

    def _split(self):
        p = self.params
        m = self.model
        if m == "SIMPLE_PINHOLE":
            return p[0], p[0], p[1], p[2], (0.0, 0.0, 0.0, 0.0)
        if m == "PINHOLE":
            return p[0], p[1], p[2], p[3], (0.0, 0.0, 0.0, 0.0)
        if m == "SIMPLE_RADIAL":
            return p[0], p[0], p[1], p[2], (p[3], 0.0, 0.0, 0.0)
        if m == "RADIAL":
            return p[0], p[0], p[1], p[2], (p[3], p[4], 0.0, 0.0)
        return p[0], p[1], p[2], p[3], (p[4], p[5], p[6], p[7])  # OPENCV

    def max_radius2(self) -> float:
        """Largest squared normalised radius where r * (1 + k1 r^2 + k2 r^4) still grows."""
        _, _, _, _, (k1, k2, _, _) = self._split()
        # d/dr [r + k1 r^3 + k2 r^5] = 1 + 3 k1 s + 5 k2 s^2 with s = r^2.
        roots = np.roots([5 * k2, 3 * k1, 1.0]) if k2 else ([-1 / (3 * k1)] if k1 else [])
        pos = [
            float(r.real)
            for r in np.atleast_1d(roots)
            if abs(complex(r).imag) < 1e-12 and r.real > 0
        ]
        return min(pos) if pos else math.inf

    def img_from_cam(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N, 2) of camera-frame points (N, 3) and a mask of valid projections
        (in front of the near plane and inside the distortion's monotonic range)."""
        xyz = np.asarray(xyz, float).reshape(-1, 3)
        fx, fy, cx, cy, (k1, k2, p1, p2) = self._split()
        z = xyz[:, 2]
        ok = z > NEAR_M
        zs = np.where(ok, z, 1.0)
        x, y = xyz[:, 0] / zs, xyz[:, 1] / zs
        r2 = x * x + y * y
        ok &= r2 < self.max_radius2()
        radial = k1 * r2 + k2 * r2 * r2
        dx = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        dy = y * radial + 2 * p2 * x * y + p1 * (r2 + 2 * y * y)
        uv = np.stack([fx * (x + dx) + cx, fy * (y + dy) + cy], axis=1)
        return uv, ok

    @classmethod
    def from_pycolmap(cls, cam) -> Camera:
        return cls(
            cam.model.name, int(cam.width), int(cam.height), tuple(float(v) for v in cam.params)
        )

    def to_json(self) -> dict:
        return {
            "model": self.model,
            "width": self.width,
            "height": self.height,
            "params": list(self.params),
        }

    @classmethod
    def from_json(cls, d: dict) -> Camera:
        return cls(
            d["model"], int(d["width"]), int(d["height"]), tuple(float(v) for v in d["params"])
        )


def project_polyline(
    camera: Camera,
    R: np.ndarray,
    t: np.ndarray,
    world: np.ndarray,
    step_m: float = 0.05,
    hidden: Callable[[np.ndarray], np.ndarray] | None = None,
) -> list[np.ndarray]:
    """The world polyline (N, 3) as pixel polylines: sampled every `step_m`, cut where a
    sample is behind the camera, outside the distortion's valid range, far outside the
    frame (drawing far off-frame coordinates is pointless and can overflow), or hidden
    (`hidden(samples) -> mask`, e.g. behind a bookcase: drawn over it, the path would
    seem to climb the bookcase)."""
    world = np.asarray(world, float).reshape(-1, 3)
    samples = [world[:1]]
    for a, b in zip(world[:-1], world[1:], strict=True):
        n = max(1, int(math.ceil(np.linalg.norm(b - a) / step_m)))
        s = np.linspace(0, 1, n + 1)[1:, None]
        samples.append(a + s * (b - a))
    pts = np.vstack(samples)
    cam = pts @ np.asarray(R, float).T + np.asarray(t, float)
    uv, ok = camera.img_from_cam(cam)
    if hidden is not None:
        ok &= ~hidden(pts)
    margin = max(camera.width, camera.height)
    ok &= (uv[:, 0] > -margin) & (uv[:, 0] < camera.width + margin)
    ok &= (uv[:, 1] > -margin) & (uv[:, 1] < camera.height + margin)
    runs, cur = [], []
    for q, good in zip(uv, ok, strict=True):
        if good:
            cur.append(q)
        elif cur:
            runs.append(np.array(cur))
            cur = []
    if cur:
        runs.append(np.array(cur))
    return [r for r in runs if len(r) >= 2]


def _arrow_head(draw, tip, direction, size: float, fill) -> None:
    d = direction / (np.linalg.norm(direction) + 1e-12)
    n = np.array([-d[1], d[0]])
    base = tip - d * size
    pts = [tuple(tip), tuple(base + n * size * 0.6), tuple(base - n * size * 0.6)]
    draw.polygon(pts, fill=fill)


def draw_path(
    image,
    camera: Camera,
    R: np.ndarray,
    t: np.ndarray,
    world_path: np.ndarray,
    color=(255, 196, 0),
    spacing_px: float = 70.0,
    hidden: Callable[[np.ndarray], np.ndarray] | None = None,
):
    """Draw the world path on a PIL image (modified in place) as a line with arrow heads
    every `spacing_px` pixels and at its end. Returns the number of pixel samples drawn."""
    from PIL import ImageDraw

    draw = ImageDraw.Draw(image)
    sx = image.width / camera.width
    sy = image.height / camera.height
    width = max(3, int(round(image.width / 120)))
    head = 5.0 * width
    drawn = 0
    for run in project_polyline(camera, R, t, world_path, hidden=hidden):
        # COLMAP pixel (0.5, 0.5) is the centre of PIL's pixel (0, 0).
        px = (run - 0.5) * [sx, sy]
        draw.line([tuple(p) for p in px], fill=(0, 0, 0), width=width + 4, joint="curve")
        draw.line([tuple(p) for p in px], fill=color, width=width, joint="curve")
        seg = np.linalg.norm(np.diff(px, axis=0), axis=1)
        along = np.concatenate([[0], np.cumsum(seg)])
        for s in np.arange(spacing_px, along[-1], spacing_px):
            k = int(np.searchsorted(along, s))
            k = min(max(k, 1), len(px) - 1)
            _arrow_head(draw, px[k], px[k] - px[k - 1], head, color)
        _arrow_head(draw, px[-1], px[-1] - px[-2], head * 1.3, color)
        drawn += len(run)
    return drawn


def to_jpeg(image, quality: int = 85) -> bytes:
    buf = io.BytesIO()
    image.convert("RGB").save(buf, format="JPEG", quality=quality)
    return buf.getvalue()
