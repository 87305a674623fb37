"""Geo-referencing: putting the model in the world frame (DESIGN.md: metres, +Y up,
floor at y = 0).

- With ground control points (CSV `image,x,y,z`: a photo's measured camera centre) a
  similarity transform maps the model's camera centres onto them. One bad control point
  must not spoil the map, so the transform is chosen by RANSAC over all triplets of
  points (few GCPs: every triplet is tried), refitted on the inliers, and the rejected
  points are reported with their residuals.
- Without GCPs the map is only up-aligned: +Y is the mean of the cameras' up axes (a
  phone held for photos is nearly upright, so the mean of many down axes is gravity),
  the floor is put at y = 0 at a low percentile of the points' heights, and the scale is
  set from an assumed camera height; the map is flagged as not metric.
"""

from __future__ import annotations

import csv
import itertools
import math
import os
from dataclasses import dataclass, field

import numpy as np


class GCPError(ValueError):
    """The GCP file is unusable (bad header, bad numbers, too few rows)."""


@dataclass(frozen=True)
class GCP:
    name: str
    xyz: tuple[float, float, float]


@dataclass(frozen=True)
class GeorefOptions:
    # A control point is an outlier when it misses the fitted transform by more than this.
    gcp_inlier_threshold_m: float = 0.10
    # Without GCPs: the assumed height of the phone above the floor, for a rough scale.
    assumed_camera_height_m: float = 1.5
    floor_percentile: float = 1.0


@dataclass
class Similarity:
    scale: float
    R: np.ndarray
    t: np.ndarray

    def apply(self, x: np.ndarray) -> np.ndarray:
        return self.scale * (np.asarray(x) @ self.R.T) + self.t

    def to_json(self) -> dict:
        return {"scale": self.scale, "rotation": self.R.tolist(), "translation": self.t.tolist()}

    def to_pycolmap(self):
        import pycolmap

        return pycolmap.Sim3d(float(self.scale), pycolmap.Rotation3d(self.R), self.t)


@dataclass
class GeorefResult:
    metric: bool
    method: str  # "gcp" | "up+floor"
    transform: Similarity
    gcp_used: list[str] = field(default_factory=list)
    gcp_rejected: list[str] = field(default_factory=list)
    gcp_residuals_m: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        return {
            "metric": self.metric,
            "method": self.method,
            "transform": self.transform.to_json(),
            "gcp_used": self.gcp_used,
            "gcp_rejected": self.gcp_rejected,
            "gcp_residuals_m": self.gcp_residuals_m,
            "warnings": self.warnings,
        }


def read_gcp_csv(path: str | os.PathLike) -> list[GCP]:
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            rows = list(csv.DictReader(f))
    except OSError as exc:
        raise GCPError(f"cannot read GCP file {path}: {exc.strerror or exc}") from None
    if not rows or not {"image", "x", "y", "z"} <= set(rows[0].keys()):
        raise GCPError(f"GCP file {path}: expected a header 'image,x,y,z'")
    out = []
    for k, r in enumerate(rows, start=2):
        try:
            xyz = (float(r["x"]), float(r["y"]), float(r["z"]))
        except (TypeError, ValueError):
            raise GCPError(f"GCP file {path}, line {k}: x, y, z must be numbers") from None
        if not all(math.isfinite(v) for v in xyz) or not (r["image"] or "").strip():
            raise GCPError(f"GCP file {path}, line {k}: bad row")
        out.append(GCP(r["image"].strip(), xyz))
    if len({g.name for g in out}) < 3:
        raise GCPError(f"GCP file {path}: needs at least 3 photos, has {len(out)}")
    return out


def umeyama(src: np.ndarray, dst: np.ndarray) -> Similarity:
    """Least-squares similarity dst ~ s R src + t (Umeyama 1991)."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1  # a reflection is not a pose change
    R = U @ D @ Vt
    var = (a**2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var) if var > 0 else 1.0
    return Similarity(s, R, mu_d - s * R @ mu_s)


def robust_similarity(
    src: np.ndarray, dst: np.ndarray, threshold: float, max_subsets: int = 500, seed: int = 0
) -> tuple[Similarity, np.ndarray]:
    """RANSAC over triplets; each triplet's consensus (residuals below `threshold`) is
    refitted and scored by its truncated squared residuals over every point (MSAC, Torr and
    Zisserman 2000), the lowest wins; returns (transform, inliers).

    Counting inliers alone let a GCP on a badly placed photo pull the fit: in varied-19,
    whose GCP photo 0023 (a blank wall, at a corner of the GCPs, 5.4 m from the next) sat
    18 cm off, a compromise put all six GCPs within the 10 cm threshold and the cameras
    4.7 cm off (median); MSAC keeps the five that agree within 2 mm and rejects 0023
    (2.9 mm). On ten other maps with exact GCPs both rules reject the same; with 1, 2 and
    3 cm of noise added to the GCPs (5 draws a map) they reject differently in 0, 2 and 2
    of 55 fits, the worst median camera error (most inliers / MSAC) 2.1 / 2.1, 6.4 / 7.4
    and 9.3 / 6.6 cm (bench/bench_gcp_fit.py, bench/results/gcp_fit.json)."""
    n = len(src)
    if n < 3:
        raise GCPError(f"need at least 3 registered control points, have {n}")
    subsets = list(itertools.combinations(range(n), 3))
    if len(subsets) > max_subsets:
        rng = np.random.default_rng(seed)
        subsets = [subsets[i] for i in rng.choice(len(subsets), max_subsets, replace=False)]
    best = None
    for sub in subsets:
        s = src[list(sub)]
        # nearly collinear triplets fix no rotation about their line
        if np.linalg.matrix_rank(s - s.mean(0), tol=1e-6 * (1 + np.abs(s).max())) < 2:
            continue
        T = umeyama(s, dst[list(sub)])
        mask = np.linalg.norm(T.apply(src) - dst, axis=1) < threshold
        if mask.sum() < 3:
            continue
        T = umeyama(src[mask], dst[mask])
        res = np.linalg.norm(T.apply(src) - dst, axis=1)
        cost = float(np.minimum(res, threshold) @ np.minimum(res, threshold))
        if best is None or cost < best[0]:
            best = (cost, T, res < threshold)
    if best is None or best[2].sum() < 3:
        # no consensus: fall back to all points, reported
        mask = np.ones(n, bool)
        return umeyama(src, dst), mask
    _, T, mask = best
    if mask.sum() >= 3:
        T = umeyama(src[mask], dst[mask])
    return T, mask


def camera_centres(rec) -> dict[str, np.ndarray]:
    return {
        rec.image(i).name: np.asarray(rec.image(i).projection_center()) for i in rec.reg_image_ids()
    }


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation taking unit vector a onto unit vector b."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(np.dot(a, b))
    if c < -1 + 1e-9:  # opposite: half turn about any axis normal to a
        axis = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def up_floor_transform(rec, options: GeorefOptions) -> Similarity:
    down = []
    centres = []
    for i in rec.reg_image_ids():
        im = rec.image(i)
        R = np.asarray(im.cam_from_world().rotation.matrix())
        down.append(R[1])  # camera +y (image down) in world coordinates
        centres.append(np.asarray(im.projection_center()))
    up = -np.mean(down, axis=0)
    R = _rotation_between(up, np.array([0.0, 1.0, 0.0]))
    pts = np.array([p.xyz for p in rec.points3D.values()]) if rec.num_points3D() else None
    cy = (np.asarray(centres) @ R.T)[:, 1]
    if pts is not None and len(pts) >= 20:
        py = (pts @ R.T)[:, 1]
        floor = float(np.percentile(py, options.floor_percentile))
    else:
        floor = float(np.min(cy)) - 1.0
    height = float(np.median(cy - floor))
    s = options.assumed_camera_height_m / height if height > 1e-9 else 1.0
    return Similarity(s, R, np.array([0.0, -s * floor, 0.0]))


def georeference(rec, gcps: list[GCP] | None, options: GeorefOptions) -> GeorefResult:
    """Transform `rec` in place into the world frame; returns what was done."""
    warnings: list[str] = []
    if gcps:
        centres = camera_centres(rec)
        usable = [g for g in gcps if g.name in centres]
        missing = [g.name for g in gcps if g.name not in centres]
        if missing:
            warnings.append(f"GCP photos not registered or not in the set: {', '.join(missing)}")
        if len(usable) >= 3:
            src = np.array([centres[g.name] for g in usable])
            dst = np.array([g.xyz for g in usable])
            T, mask = robust_similarity(src, dst, options.gcp_inlier_threshold_m)
            res = np.linalg.norm(T.apply(src) - dst, axis=1)
            if len(usable) == 3:
                warnings.append("only 3 control points: a bad one cannot be detected")
            worst = float(res[mask].max())
            # The GCPs' frame is still the best guess, but a map whose GCPs do not agree
            # with it is not called metric: its scale and shape are wrong somewhere.
            agree = worst <= options.gcp_inlier_threshold_m
            if not agree:
                warnings.append(
                    f"no 3 control points agree with the model within "
                    f"{options.gcp_inlier_threshold_m} m (worst {worst:.2f} m): the model or "
                    "the GCP file is wrong; the map is not called metric"
                )
            off = [(g.name, float(r)) for g, r, m in zip(usable, res, mask, strict=True) if not m]
            if off:
                warnings.append(
                    f"{len(off)} of {len(usable)} GCPs disagree with the model ("
                    + ", ".join(f"{n} by {r:.2f} m" for n, r in off)
                    + "): a wrong GCP, or a part of the map placed wrongly (a bend at a weak "
                    "link, or a false join of two places that look alike); the map is "
                    "metric where the GCPs it used are"
                )
            rec.transform(T.to_pycolmap())
            return GeorefResult(
                metric=agree,
                method="gcp",
                transform=T,
                gcp_used=[g.name for g, m in zip(usable, mask, strict=True) if m],
                gcp_rejected=[g.name for g, m in zip(usable, mask, strict=True) if not m],
                gcp_residuals_m={
                    g.name: round(float(r), 4) for g, r in zip(usable, res, strict=True)
                },
                warnings=warnings,
            )
        warnings.append(
            f"only {len(usable)} GCP photos registered (3 needed): the map is up-aligned only"
        )
    T = up_floor_transform(rec, options)
    rec.transform(T.to_pycolmap())
    return GeorefResult(metric=False, method="up+floor", transform=T, warnings=warnings)
