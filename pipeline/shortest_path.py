"""Exact shortest paths in a polygon with holes, by a visibility graph.

The shortest path between two points of a polygonal free space bends only at the free space's
reflex vertices (convex corners of the obstacles), so a graph over those vertices, with an
edge wherever the straight segment stays in the free space, holds the optimum. Used for the
ground-truth route lengths of the rendered scenes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from shapely.geometry import MultiPolygon, Point, Polygon

_EPS = 1e-7


def free_space(room: Polygon, obstacles: list[Polygon], radius: float, quad_segs: int = 16):
    """The area an agent of `radius` can stand in: the room shrunk by the radius minus the
    obstacles grown by it. May be a MultiPolygon when the room is cut in parts."""
    grown = shapely.union_all([o.buffer(radius, quad_segs=quad_segs) for o in obstacles])
    return room.buffer(-radius, quad_segs=quad_segs, join_style="mitre").difference(grown)


def _rings(poly: Polygon):
    yield np.asarray(poly.exterior.coords)[:-1], True
    for ring in poly.interiors:
        yield np.asarray(ring.coords)[:-1], False


def _reflex_vertices(geom) -> np.ndarray:
    """Vertices where the free space turns away from itself (concave from inside)."""
    polys = list(geom.geoms) if isinstance(geom, MultiPolygon) else [geom]
    out = []
    for poly in polys:
        poly = shapely.geometry.polygon.orient(poly, sign=1.0)  # exterior CCW, holes CW
        for pts, _exterior in _rings(poly):
            prev = np.roll(pts, 1, axis=0)
            nxt = np.roll(pts, -1, axis=0)
            a, b = pts - prev, nxt - pts
            cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
            # The interior lies to the left of every ring with this orientation, so a right
            # turn (cross < 0) is a reflex corner of the free space.
            out.append(pts[cross < -_EPS])
    return np.concatenate(out) if out else np.zeros((0, 2))


@dataclass
class VisibilityGraph:
    free: Polygon | MultiPolygon
    nodes: np.ndarray  # (n, 2)
    dist: np.ndarray  # (n, n) segment lengths, inf where not visible

    @classmethod
    def build(cls, free) -> VisibilityGraph:
        nodes = _reflex_vertices(free)
        n = len(nodes)
        dist = np.full((n, n), np.inf)
        if n:
            i, j = np.triu_indices(n, 1)
            ok = _visible(free, nodes[i], nodes[j])
            d = np.linalg.norm(nodes[i] - nodes[j], axis=1)
            dist[i[ok], j[ok]] = d[ok]
            dist[j[ok], i[ok]] = d[ok]
        return cls(free, nodes, dist)

    def shortest(self, a, b) -> tuple[float, np.ndarray]:
        """Length and vertices of the shortest path from plan point a to b (both inside the
        free space); (inf, empty) when b cannot be reached."""
        a, b = np.asarray(a, float), np.asarray(b, float)
        for p in (a, b):
            if not self.free.buffer(1e-6).covers(Point(p)):
                raise ValueError(f"point {p.tolist()} is not in the free space")
        if _visible(self.free, a[None], b[None])[0]:
            return float(np.linalg.norm(b - a)), np.stack([a, b])
        n = len(self.nodes)
        ends = np.stack([a, b])
        m = n + 2
        w = np.full((m, m), np.inf)
        w[:n, :n] = self.dist
        for k, p in enumerate(ends):
            vis = _visible(self.free, np.repeat(p[None], n, 0), self.nodes)
            d = np.linalg.norm(self.nodes - p, axis=1)
            w[n + k, :n] = np.where(vis, d, np.inf)
            w[:n, n + k] = w[n + k, :n]
        rows, cols = np.nonzero(np.isfinite(w))
        graph = csr_matrix((w[rows, cols], (rows, cols)), shape=(m, m))
        dist, pred = dijkstra(graph, indices=n, return_predecessors=True)
        if not np.isfinite(dist[n + 1]):
            return float("inf"), np.zeros((0, 2))
        allpts = np.concatenate([self.nodes, ends])
        path, k = [n + 1], n + 1
        while k != n:
            k = pred[k]
            path.append(k)
        return float(dist[n + 1]), allpts[path[::-1]]


def _visible(free, p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """For each pair, whether the segment p-q lies in the free space (touching its boundary
    allowed: a shortest path grazes the obstacles)."""
    region = free.buffer(1e-6)
    shapely.prepare(region)
    lines = shapely.linestrings(np.stack([p, q], axis=1))
    return shapely.covers(region, lines)


def shortest_path(free, a, b) -> tuple[float, np.ndarray]:
    return VisibilityGraph.build(free).shortest(a, b)


def path_length(path) -> float:
    path = np.asarray(path, float)
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()) if len(path) > 1 else 0.0


__all__ = ["VisibilityGraph", "free_space", "path_length", "shortest_path"]
