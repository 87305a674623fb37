"""Navigation mesh build (build side): the walkable area shrunk by the agent radius,
triangulated by GEOS through shapely (constrained Delaunay, no added vertices; adjacency
from shared edges; `triangulate.triangulate_free_space`).

Parameters (units, limits):
- `agent_radius_m` (m, >= 0): clearance kept from every obstacle and wall; default 0.25.
- `quad_segs` (segments per quarter circle, >= 1): rounding of the shrunk corners. The
  true free space has round corners; 8 segments keep a route within 0.1% of the optimum
  around one, at a few extra vertices per corner.
- `max_area_m2` (m^2, > 0 or None): largest triangle. Small triangles make the A* corridor
  follow the true geodesic more closely; None leaves the plain constrained triangulation.
  GEOS refines nothing, so the free space is cut along a lattice of equilateral
  triangles of this area first (no triangle inside one is larger) and the pieces'
  triangulations joined without T-junctions (`triangulate.py`).
- `grid_cell_m` (m, > 0): cell of the point-location grid.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import MultiPolygon, Polygon

from pipeline.navigation.meshfile import NavMesh
from pipeline.navigation.triangulate import triangulate_free_space


class NavMeshBuildError(ValueError):
    """The walkable area leaves no room for the agent."""


@dataclass(frozen=True)
class NavMeshParams:
    agent_radius_m: float = 0.25
    quad_segs: int = 8
    max_area_m2: float | None = 1.0
    grid_cell_m: float = 0.5
    # Pieces of free space smaller than this are dropped (m^2): nobody stands there.
    min_piece_m2: float = 0.05
    simplify_m: float = 0.01


def shrink_walkable(walkable: Polygon | MultiPolygon, p: NavMeshParams) -> MultiPolygon:
    """Walkable area minus a band of the agent radius along every wall and obstacle."""
    free = (
        walkable.buffer(-p.agent_radius_m, quad_segs=p.quad_segs) if p.agent_radius_m else walkable
    )
    # Round corners of a noisy outline leave runs of nearly collinear vertices; dropping
    # them keeps the mesh (and the search) small and moves the boundary by < 1 cm.
    free = shapely.make_valid(free.simplify(p.simplify_m))
    parts = [g for g in getattr(free, "geoms", [free]) if isinstance(g, Polygon)]
    parts = [shapely.orient_polygons(g) for g in parts if g.area >= p.min_piece_m2]
    if not parts:
        raise NavMeshBuildError(
            f"no free space is left for an agent of radius {p.agent_radius_m} m"
        )
    return MultiPolygon(parts)


def _grid(vertices: np.ndarray, triangles: np.ndarray, cell: float):
    lo = vertices.min(axis=0) - 1e-6
    hi = vertices.max(axis=0) + 1e-6
    shape = (int(np.ceil((hi[0] - lo[0]) / cell)) + 1, int(np.ceil((hi[1] - lo[1]) / cell)) + 1)
    tri_xy = vertices[triangles]
    cmin = np.floor((tri_xy.min(axis=1) - lo) / cell).astype(int)
    cmax = np.floor((tri_xy.max(axis=1) - lo) / cell).astype(int)
    buckets: list[list[int]] = [[] for _ in range(shape[0] * shape[1])]
    for t in range(len(triangles)):
        for i in range(cmin[t, 0], cmax[t, 0] + 1):
            for j in range(cmin[t, 1], cmax[t, 1] + 1):
                buckets[i * shape[1] + j].append(t)
    indptr = np.zeros(len(buckets) + 1, dtype=np.int64)
    indptr[1:] = np.cumsum([len(b) for b in buckets])
    indices = np.array([t for b in buckets for t in b], dtype=np.int64)
    return lo, shape, indptr, indices


def reflex_corners(free: MultiPolygon) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Corners where the free space turns away from itself, with their ring neighbours.

    A shortest path in a polygon bends only at these, so they are the visibility graph's
    nodes; the neighbours let the query keep only corners a path can wrap around."""
    nodes, prev, nxt = [], [], []
    for poly in free.geoms:
        poly = shapely.geometry.polygon.orient(poly, sign=1.0)  # exterior CCW, holes CW
        for ring in [poly.exterior, *poly.interiors]:
            pts = np.asarray(ring.coords)[:-1]
            a, b = np.roll(pts, 1, axis=0), np.roll(pts, -1, axis=0)
            u, v = pts - a, b - pts
            # Interior on the left of every ring: a right turn is a reflex corner.
            reflex = (u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]) < -1e-9
            nodes.append(pts[reflex])
            prev.append(a[reflex])
            nxt.append(b[reflex])
    if not nodes:
        z = np.zeros((0, 2))
        return z, z, z
    return np.concatenate(nodes), np.concatenate(prev), np.concatenate(nxt)


def _tangent(p: np.ndarray, v: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether the line p->v touches the corner v from outside (its ring neighbours a and
    b lie on one side): only then can a shortest path bend at v coming from p."""
    d = v - p
    ca = d[..., 0] * (a - v)[..., 1] - d[..., 1] * (a - v)[..., 0]
    cb = d[..., 0] * (b - v)[..., 1] - d[..., 1] * (b - v)[..., 0]
    return ca * cb >= -1e-12


def visibility_graph(free: MultiPolygon):
    """(nodes, prev, next, all-pairs distances, predecessors) of the free space."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import dijkstra

    nodes, prev, nxt = reflex_corners(free)
    n = len(nodes)
    if n == 0:
        return nodes, prev, nxt, np.zeros((0, 0)), np.zeros((0, 0), dtype=np.int32)
    i, j = np.triu_indices(n, 1)
    # Only bitangent segments can be part of a shortest path; testing them first keeps the
    # expensive containment test to a fraction of the pairs.
    keep = _tangent(nodes[i], nodes[j], prev[j], nxt[j]) & _tangent(
        nodes[j], nodes[i], prev[i], nxt[i]
    )
    i, j = i[keep], j[keep]
    region = free.buffer(1e-6)  # touching the boundary is allowed: paths graze corners
    shapely.prepare(region)
    ok = shapely.covers(region, shapely.linestrings(np.stack([nodes[i], nodes[j]], axis=1)))
    i, j = i[ok], j[ok]
    d = np.linalg.norm(nodes[i] - nodes[j], axis=1)
    graph = csr_matrix((np.r_[d, d], (np.r_[i, j], np.r_[j, i])), shape=(n, n))
    dist, pred = dijkstra(graph, directed=False, return_predecessors=True)
    return nodes, prev, nxt, dist, pred.astype(np.int32)


def build_navmesh(
    walkable: Polygon | MultiPolygon, params: NavMeshParams | None = None, meta: dict | None = None
) -> NavMesh:
    """Triangulate the walkable area shrunk by the agent radius."""
    p = params or NavMeshParams()
    t0 = time.perf_counter()
    free = shrink_walkable(walkable, p)
    # Counter-clockwise triangles (they make the funnel's left/right tests uniform);
    # neighbors[t, k] is across the edge opposite corner k, -1 at a wall.
    verts, tris, nbrs = triangulate_free_space(free, p.max_area_m2)
    lo, shape, indptr, indices = _grid(verts, tris, p.grid_cell_m)
    vg_nodes, vg_prev, vg_next, vg_dist, vg_pred = visibility_graph(free)
    info = dict(meta or {})
    info.update(
        agent_radius_m=p.agent_radius_m,
        quad_segs=p.quad_segs,
        max_area_m2=p.max_area_m2,
        n_vertices=len(verts),
        n_triangles=len(tris),
        n_graph_nodes=len(vg_nodes),
        free_area_m2=round(free.area, 3),
        build_s=round(time.perf_counter() - t0, 3),
    )
    return NavMesh(
        vertices=verts,
        triangles=tris,
        neighbors=nbrs,
        agent_radius_m=p.agent_radius_m,
        free_wkb=shapely.to_wkb(free),
        grid_origin=lo,
        grid_cell_m=p.grid_cell_m,
        grid_shape=shape,
        grid_indptr=indptr,
        grid_indices=indices,
        vg_nodes=vg_nodes,
        vg_prev=vg_prev,
        vg_next=vg_next,
        vg_dist=vg_dist,
        vg_pred=vg_pred,
        meta=info,
    )
