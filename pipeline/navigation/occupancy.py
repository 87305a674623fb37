"""Free-space evidence: the rays of a photo map carved into a voxel grid (build side).

Every observation of a map point is a ray from the photo's camera centre to the point,
through empty space. A plan grid (x, z) with height bands (y) counts, per voxel, the map
points in it (hits) and the rays that crossed it (passes), as OctoMap's log-odds does
(Hornung et al. 2013): a voxel is occupied when hits outweigh passes, free when passes
outweigh hits, unknown when no ray or point reached it. Heights are above the floor
(y = 0 after geo-referencing); only the heights a walking person sweeps are kept.

    grid = carve(points, cameras, obs_point, obs_cam, OccupancyParams(), bounds)
    occupied = grid.occupied()          # (nx, nz, nb) bool
    seen = grid.seen_below(1.0)         # (nx, nz) bool: a ray crossed the cell below 1 m

Units: metres. Pure numpy; memory is bounded by `max_samples` per chunk.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class OccupancyParams:
    # Plan cell and height band of a voxel (m).
    cell_m: float = 0.05
    band_m: float = 0.1
    # Heights kept (m above the floor): from the floor to what a walking person sweeps.
    min_height_m: float = 0.0
    max_height_m: float = 2.0
    # A ray stops carving this far before its point (m): the point lies on a surface, and
    # a ray that meets a surface at angle a passes within one voxel of it over the last
    # cell / sin(a); 0.2 m keeps rays at 15 degrees or more off the surface's voxels.
    stop_short_m: float = 0.2
    # Rays are sampled every `step_m` along their length (m); consecutive samples in one
    # voxel count once. Half a cell: every voxel a ray crosses gets a sample except the
    # corners it grazes (at one cell, a sample on a cell boundary skipped the next cell:
    # 14% of the voxels of level rays got no pass).
    step_m: float = 0.025
    # Log-odds of one hit and one pass (OctoMap's defaults: p = 0.7 and 0.4).
    log_hit: float = 0.85
    log_pass: float = -0.4
    # Samples carved per chunk (memory: about 40 bytes each).
    max_samples: int = 4_000_000


@dataclass
class OccupancyGrid:
    origin: np.ndarray  # (2,) plan corner (x, z) of cell (0, 0)
    params: OccupancyParams
    hits: np.ndarray  # (nx, nz, nb) int32
    passes: np.ndarray  # (nx, nz, nb) int32
    rays: int = 0
    samples: int = 0

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.hits.shape

    def log_odds(self) -> np.ndarray:
        p = self.params
        return self.hits * p.log_hit + self.passes * p.log_pass

    def occupied(self) -> np.ndarray:
        """Voxels whose points outweigh the rays through them."""
        return (self.hits > 0) & (self.log_odds() > 0)

    def band_of(self, height_m: float) -> int:
        p = self.params
        return int(np.clip(np.floor((height_m - p.min_height_m) / p.band_m), 0, self.shape[2]))

    def seen_below(self, height_m: float, min_passes: int = 1) -> np.ndarray:
        """Plan cells that at least `min_passes` rays crossed below `height_m`."""
        k = self.band_of(height_m)
        return self.passes[:, :, :k].sum(axis=2) >= min_passes

    def lowest_crossing_m(self, min_passes: int = 1) -> np.ndarray:
        """(nx, nz): the bottom of the lowest band `min_passes` rays crossed in each plan
        cell, above the floor; the top of the grid where none did."""
        crossed = self.passes >= min_passes
        nb = self.shape[2]
        lowest = np.where(crossed.any(axis=2), np.argmax(crossed, axis=2), nb)
        return self.params.min_height_m + lowest * self.params.band_m

    def cell_of(self, xz: np.ndarray) -> np.ndarray:
        """(N, 2) integer cell indices of plan points (may lie outside the grid)."""
        return np.floor((np.asarray(xz, float) - self.origin) / self.params.cell_m).astype(np.int64)

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Plan coordinates of the cell centres along x and z."""
        c = self.params.cell_m
        nx, nz, _ = self.shape
        return self.origin[0] + (np.arange(nx) + 0.5) * c, self.origin[1] + (
            np.arange(nz) + 0.5
        ) * c


def _flat_index(xyz: np.ndarray, origin: np.ndarray, shape, p: OccupancyParams):
    """Flat voxel index of world points (x, height, z), and the mask of those inside."""
    ix = np.floor((xyz[:, 0] - origin[0]) / p.cell_m).astype(np.int64)
    iz = np.floor((xyz[:, 2] - origin[1]) / p.cell_m).astype(np.int64)
    ib = np.floor((xyz[:, 1] - p.min_height_m) / p.band_m).astype(np.int64)
    nx, nz, nb = shape
    ok = (ix >= 0) & (ix < nx) & (iz >= 0) & (iz < nz) & (ib >= 0) & (ib < nb)
    return (ix * nz + iz) * nb + ib, ok


def carve(
    points: np.ndarray,
    cameras: np.ndarray,
    obs_point: np.ndarray,
    obs_cam: np.ndarray,
    params: OccupancyParams | None = None,
    bounds: tuple[float, float, float, float] | None = None,
) -> OccupancyGrid:
    """Hits of `points` (N, 3; heights above the floor) and passes of the rays
    cameras[obs_cam[k]] -> points[obs_point[k]]; `bounds` (minx, minz, maxx, maxz) is
    the plan area of the grid (default: the points and cameras)."""
    p = params or OccupancyParams()
    points = np.asarray(points, float).reshape(-1, 3)
    cameras = np.asarray(cameras, float).reshape(-1, 3)
    if bounds is None:
        allxz = np.vstack([points[:, [0, 2]], cameras[:, [0, 2]]])
        lo, hi = allxz.min(axis=0), allxz.max(axis=0)
    else:
        lo, hi = np.array(bounds[:2], float), np.array(bounds[2:], float)
    origin = lo - p.cell_m
    nx, nz = (np.ceil((hi - origin) / p.cell_m).astype(int) + 2).tolist()
    nb = max(1, int(np.ceil((p.max_height_m - p.min_height_m) / p.band_m)))
    shape = (nx, nz, nb)
    size = nx * nz * nb
    idx, ok = _flat_index(points, origin, shape, p)
    hits = np.bincount(idx[ok], minlength=size).astype(np.int32)

    a = cameras[np.asarray(obs_cam, np.int64)]
    b = points[np.asarray(obs_point, np.int64)]
    d = b - a
    length = np.linalg.norm(d, axis=1)
    # Each ray is carved from the camera to `stop_short_m` before its point, and only
    # within the kept heights: a ray up to the ceiling leaves them at max_height_m.
    t_end = 1.0 - p.stop_short_m / np.maximum(length, 1e-9)
    dy = d[:, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_top = np.where(dy > 0, (p.max_height_m - a[:, 1]) / dy, np.inf)
        t_bottom = np.where(dy < 0, (p.min_height_m - a[:, 1]) / dy, np.inf)
    t_end = np.minimum(t_end, np.minimum(t_top, t_bottom))
    carve_len = t_end * length
    keep = carve_len > 0
    a, d, length, carve_len = a[keep], d[keep], length[keep], carve_len[keep]
    n = np.ceil(carve_len / p.step_m).astype(np.int64)
    passes = np.zeros(size, np.int64)
    total = 0
    start = 0
    csum = np.cumsum(n)
    while start < len(n):
        base = csum[start - 1] if start else 0
        stop = int(np.searchsorted(csum, base + p.max_samples, side="right"))
        stop = max(stop, start + 1)
        nn = n[start:stop]
        ray = np.repeat(np.arange(start, stop), nn)
        # Position of each sample along its ray: 0, 1, ... n-1 steps from the camera.
        first = np.repeat(np.cumsum(nn) - nn, nn)
        k = np.arange(len(ray)) - first
        t = (k * p.step_m) / length[ray]
        xyz = a[ray] + d[ray] * t[:, None]
        fi, inside = _flat_index(xyz, origin, shape, p)
        # One pass per ray and voxel: consecutive samples of a ray in one voxel count once.
        fi = fi[inside]
        rr = ray[inside]
        new = np.ones(len(fi), bool)
        new[1:] = (fi[1:] != fi[:-1]) | (rr[1:] != rr[:-1])
        passes += np.bincount(fi[new], minlength=size)
        total += len(ray)
        start = stop
    return OccupancyGrid(
        origin=origin,
        params=p,
        hits=hits.reshape(shape),
        passes=passes.astype(np.int32).reshape(shape),
        rays=int(len(n)),
        samples=int(total),
    )


def view_sectors(
    cameras: np.ndarray,
    points: np.ndarray,
    obs_point: np.ndarray,
    obs_cam: np.ndarray,
    grid: OccupancyGrid,
    sector_deg: float = 2.0,
    fill_sectors: int = 5,
    stop_short_m: float = 0.2,
) -> np.ndarray:
    """(nx, nz) plan cells some camera looked across: in each `sector_deg` azimuth sector
    of a camera, the plan segment from the camera to `stop_short_m` before the farthest
    point it saw there. A sector without points (a plain wall, featureless floor) takes
    the nearer of its neighbours' depths within `fill_sectors` sectors, so that the floor
    in front of a bare wall between two posters counts as looked at. Heights are ignored:
    this says where a camera looked, not what is free at which height."""
    nb = int(round(360.0 / sector_deg))
    cam_xz = cameras[obs_cam][:, [0, 2]]
    d = points[obs_point][:, [0, 2]] - cam_xz
    dist = np.linalg.norm(d, axis=1)
    az = np.floor((np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 360.0) / sector_deg).astype(int) % nb
    depth = np.zeros((len(cameras), nb))
    np.maximum.at(depth, (obs_cam, az), dist)
    # Empty sectors borrow the smaller depth of the nearest filled ones on both sides.
    filled = depth.copy()
    for k in range(1, fill_sectors + 1):
        left, right = np.roll(depth, k, axis=1), np.roll(depth, -k, axis=1)
        both = np.where((left > 0) & (right > 0), np.minimum(left, right), 0.0)
        filled = np.where(filled > 0, filled, both)
    ci, si = np.nonzero(filled > stop_short_m)
    reach = filled[ci, si] - stop_short_m
    theta = np.radians((si + 0.5) * sector_deg)
    step = grid.params.cell_m
    n = np.ceil(reach / step).astype(np.int64)
    seen = np.zeros(grid.shape[:2], bool)
    nx, nz = seen.shape
    start, csum = 0, np.cumsum(n)
    while start < len(n):
        base = csum[start - 1] if start else 0
        stop = max(
            int(np.searchsorted(csum, base + grid.params.max_samples, side="right")), start + 1
        )
        nn = n[start:stop]
        ray = np.repeat(np.arange(start, stop), nn)
        k = np.arange(len(ray)) - np.repeat(np.cumsum(nn) - nn, nn)
        s = k * step
        x = cameras[ci[ray], 0] + np.cos(theta[ray]) * s
        z = cameras[ci[ray], 2] + np.sin(theta[ray]) * s
        ij = grid.cell_of(np.column_stack([x, z]))
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < nx) & (ij[:, 1] >= 0) & (ij[:, 1] < nz)
        seen[ij[ok, 0], ij[ok, 1]] = True
        start = stop
    return seen
