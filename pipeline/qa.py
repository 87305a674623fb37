"""Map quality views for operators: the top view of a map (cloud, cameras with their
viewing directions) and the coverage heat map of viewing angles (the study's QA view).

Pure functions over arrays in the world frame (DESIGN.md: +Y up, plan coordinates (x, z)).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

N_SECTORS = 8  # heading sectors of 45 degrees


@dataclass(frozen=True)
class CoverageOptions:
    cell_m: float = 0.5  # side of a heat-map cell, metres
    radius_m: float = 1.0  # a camera counts for the cells whose centre is this close, metres
    margin_m: float = 0.5  # extent beyond the cameras and points, metres


def headings_deg(view_dirs: np.ndarray) -> np.ndarray:
    """DESIGN.md heading of each viewing direction: atan2(dz, dx), in [-180, 180)."""
    h = np.degrees(np.arctan2(view_dirs[:, 2], view_dirs[:, 0]))
    return np.where(h >= 180.0, h - 360.0, h)


def plan_extent(
    points_xz: np.ndarray, cams_xz: np.ndarray, margin_m: float
) -> tuple[float, float, float, float]:
    """(xmin, zmin, xmax, zmax): the cameras and the bulk of the cloud (1-99 percentiles,
    so a few far outliers do not shrink the picture)."""
    parts = [cams_xz] if len(cams_xz) else []
    if len(points_xz):
        parts.append(np.percentile(points_xz, [1, 99], axis=0))
    if not parts:
        return (0.0, 0.0, 1.0, 1.0)
    allp = np.vstack(parts)
    lo = allp.min(axis=0) - margin_m
    hi = allp.max(axis=0) + margin_m
    return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))


def coverage_grid(
    cams_xz: np.ndarray,
    headings: np.ndarray,
    extent: tuple[float, float, float, float],
    options: CoverageOptions = CoverageOptions(),
) -> np.ndarray:
    """Share of the 8 heading sectors seen from near each cell: rows along z, columns along x.

    A cell where photos look in every direction scores 1: a user standing there can be
    localised whichever way they face. 0 means no photo was taken near it.
    """
    xmin, zmin, xmax, zmax = extent
    nx = max(1, int(np.ceil((xmax - xmin) / options.cell_m)))
    nz = max(1, int(np.ceil((zmax - zmin) / options.cell_m)))
    if len(cams_xz) == 0:
        return np.zeros((nz, nx))
    cx = xmin + (np.arange(nx) + 0.5) * options.cell_m
    cz = zmin + (np.arange(nz) + 0.5) * options.cell_m
    centres = np.stack(np.meshgrid(cx, cz), axis=-1).reshape(-1, 2)  # (nz*nx, 2)
    sector = ((headings + 180.0) // (360.0 / N_SECTORS)).astype(int) % N_SECTORS
    d2 = ((centres[:, None, :] - cams_xz[None, :, :]) ** 2).sum(-1)
    near = d2 <= options.radius_m**2  # (cells, cams)
    seen = np.zeros((len(centres), N_SECTORS), dtype=bool)
    for s in range(N_SECTORS):
        seen[:, s] = near[:, sector == s].any(axis=1)
    return (seen.sum(axis=1) / N_SECTORS).reshape(nz, nx)


def top_view(
    points_xyz: np.ndarray,
    cam_centres: np.ndarray,
    view_dirs: np.ndarray,
    cam_names: list[str],
    *,
    max_points: int = 20000,
    options: CoverageOptions = CoverageOptions(),
    seed: int = 0,
) -> dict:
    """Everything the dashboard's top view draws, as JSON-ready lists (plan coordinates)."""
    points_xyz = np.asarray(points_xyz, dtype=float).reshape(-1, 3)
    cam_centres = np.asarray(cam_centres, dtype=float).reshape(-1, 3)
    view_dirs = np.asarray(view_dirs, dtype=float).reshape(-1, 3)
    pts = points_xyz
    if len(pts) > max_points:
        # A fixed seed keeps the picture stable between page loads.
        pts = pts[np.random.default_rng(seed).choice(len(pts), max_points, replace=False)]
    pxz = pts[:, [0, 2]]
    cxz = cam_centres[:, [0, 2]]
    heads = headings_deg(view_dirs) if len(view_dirs) else np.zeros(0)
    extent = plan_extent(pxz, cxz, options.margin_m)
    grid = coverage_grid(cxz, heads, extent, options)
    covered = grid > 0
    return {
        "extent": list(extent),
        "points": np.round(pxz, 3).tolist(),
        "points_y": np.round(pts[:, 1], 3).tolist(),
        "points_total": int(len(points_xyz)),
        "cameras": [
            {
                "name": n,
                "x": round(float(c[0]), 3),
                "z": round(float(c[1]), 3),
                "heading_deg": round(float(h), 1),
            }
            for n, c, h in zip(cam_names, cxz, heads, strict=True)
        ],  # fmt: skip
        "coverage": {
            "cell_m": options.cell_m,
            "origin": [extent[0], extent[1]],
            "values": np.round(grid, 3).tolist(),
            "sectors": N_SECTORS,
            # Of the cells with any photo, the share seen in every direction.
            "full_share": round(float((grid[covered] >= 1.0).mean()), 3) if covered.any() else 0.0,
            "mean_covered": round(float(grid[covered].mean()), 3) if covered.any() else 0.0,
        },
        "options": asdict(options),
    }
