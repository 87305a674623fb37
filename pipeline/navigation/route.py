"""Route query (query side), two methods over one loaded navigation mesh:

- `visibility` (default): exact shortest path. The mesh file holds the visibility graph of
  the free space with all-pairs distances between its reflex corners, so a query only tests
  which corners the goal sees, then walks the start's corners in order of the best total
  length until the first one it sees: that one is optimal.
- `funnel`: A* over the triangles, then the funnel (string pulling) through the corridor.
  Fast but not optimal when A* picks the wrong side of an obstacle (measured up to ~5%
  longer on the library scene with the former Triangle mesh, bench/bench_navigation.py;
  with the GEOS mesh, 500 random pairs on full-1's true plan: mean 1.005, p95 1.022,
  max 1.13 x the exact length).

Only the artefact module is imported from the navigation package: a service that answers
routes never loads the build code (open3d).

- A start or goal off the mesh is moved to the nearest free point if that is within
  `max_snap_m` (default 1 m); farther away is a `RouteError` that says how far.
- A goal in a part of the floor the start cannot reach gives a partial route to the
  reachable point nearest the goal, with `partial=True` and the reason.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field

import numpy as np
import shapely

from pipeline.navigation.meshfile import NavMesh


class RouteError(ValueError):
    """The query cannot be answered (a point far from any walkable floor)."""


@dataclass
class Route:
    path: list[list[float]]  # [[x, y, z], ...] on the floor (y = 0)
    length_m: float
    partial: bool = False
    reason: str | None = None
    snapped_m: dict = field(default_factory=lambda: {"from": 0.0, "to": 0.0})
    triangles_expanded: int = 0

    @property
    def plan(self) -> np.ndarray:
        return np.array([[p[0], p[2]] for p in self.path])

    def to_json(self) -> dict:
        out = {
            "length_m": round(self.length_m, 3),
            "path": [[round(v, 3) for v in p] for p in self.path],
            "partial": self.partial,
            "snapped_m": {k: round(v, 3) for k, v in self.snapped_m.items()},
        }
        if self.reason:
            out["reason"] = self.reason
        return out


def _triarea2(a, b, c) -> float:
    # Twice the signed area with the funnel's sign: > 0 when c is right of a->b.
    return (c[0] - a[0]) * (b[1] - a[1]) - (b[0] - a[0]) * (c[1] - a[1])


def _closest_on_segment(p, a, b):
    ax, ay = b[0] - a[0], b[1] - a[1]
    L = ax * ax + ay * ay
    t = 0.0 if L == 0 else max(0.0, min(1.0, ((p[0] - a[0]) * ax + (p[1] - a[1]) * ay) / L))
    return (a[0] + t * ax, a[1] + t * ay)


METHODS = ("visibility", "funnel")


class Router:
    """Answers route queries from one loaded mesh; build it once and reuse it."""

    def __init__(self, mesh: NavMesh, method: str = "visibility"):
        if method not in METHODS:
            raise ValueError(f"unknown route method {method!r} (one of {METHODS})")
        self.mesh = mesh
        self.method = method
        V = mesh.vertices
        T = mesh.triangles
        # Plain Python lists: the search touches single elements, where numpy is slow.
        self._v = [tuple(map(float, v)) for v in V]
        self._tri = [tuple(int(i) for i in t) for t in T]
        self._nbr = [tuple(int(i) for i in n) for n in mesh.neighbors]
        mids = (V[T[:, [1, 2, 0]]] + V[T[:, [2, 0, 1]]]) / 2  # edge k is opposite corner k
        self._mid = [[tuple(map(float, m)) for m in row] for row in mids]
        self._free = shapely.from_wkb(mesh.free_wkb)
        shapely.prepare(self._free)
        self._grid_lo = mesh.grid_origin
        self._cell = mesh.grid_cell_m
        self._shape = mesh.grid_shape
        self._indptr = mesh.grid_indptr.tolist()
        self._indices = mesh.grid_indices.tolist()
        # Visibility tests allow touching the boundary: shortest paths graze the corners.
        self._region = self._free.buffer(1e-6)
        shapely.prepare(self._region)
        self._parts = list(getattr(self._free, "geoms", [self._free]))
        self._nodes = mesh.vg_nodes
        self._prev = mesh.vg_prev
        self._next = mesh.vg_next
        self._dist = mesh.vg_dist
        self._pred = mesh.vg_pred

    # ---- point location -------------------------------------------------------------
    def _inside(self, t: int, p, eps: float = 1e-9) -> bool:
        a, b, c = (self._v[i] for i in self._tri[t])
        # CCW triangles: inside is left of every edge.
        return (
            (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]) >= -eps
            and (c[0] - b[0]) * (p[1] - b[1]) - (c[1] - b[1]) * (p[0] - b[0]) >= -eps
            and (a[0] - c[0]) * (p[1] - c[1]) - (a[1] - c[1]) * (p[0] - c[0]) >= -eps
        )

    def locate(self, p) -> int:
        """Index of the triangle that holds plan point p, or -1."""
        i = int((p[0] - self._grid_lo[0]) // self._cell)
        j = int((p[1] - self._grid_lo[1]) // self._cell)
        if not (0 <= i < self._shape[0] and 0 <= j < self._shape[1]):
            return -1
        k = i * self._shape[1] + j
        for t in self._indices[self._indptr[k] : self._indptr[k + 1]]:
            if self._inside(t, p):
                return t
        return -1

    def _nearest_triangle(self, p, max_d: float = 1e-6) -> int:
        i0 = int((p[0] - self._grid_lo[0]) // self._cell)
        j0 = int((p[1] - self._grid_lo[1]) // self._cell)
        best, best_d = -1, max_d
        for i in range(i0 - 1, i0 + 2):
            for j in range(j0 - 1, j0 + 2):
                if not (0 <= i < self._shape[0] and 0 <= j < self._shape[1]):
                    continue
                k = i * self._shape[1] + j
                for t in self._indices[self._indptr[k] : self._indptr[k + 1]]:
                    d = math.dist(p, self._closest_in_triangle(t, p))
                    if d <= best_d:
                        best, best_d = t, d
        return best

    def snap(self, p, max_snap_m: float = 1.0, what: str = "point") -> tuple[tuple, int, float]:
        """(point on the mesh, its triangle, distance moved)."""
        p = (float(p[0]), float(p[1]))
        t = self.locate(p)
        if t >= 0:
            return p, t, 0.0
        q = shapely.shortest_line(shapely.Point(p), self._free).coords[1]
        d = math.dist(p, q)
        if d > max_snap_m:
            raise RouteError(
                f"{what} ({p[0]:.2f}, {p[1]:.2f}) is {d:.2f} m from the nearest walkable floor "
                f"(at most {max_snap_m:g} m): it is outside the mapped area or inside an obstacle"
            )
        t = self.locate(q)
        if t < 0:
            # The nearest point lies on the mesh's boundary, where rounding can put it a hair
            # outside every triangle: take the triangle nearest to it.
            t = self._nearest_triangle(q)
        if t < 0:
            raise RouteError(f"{what} could not be placed on the navigation mesh")
        return q, t, d

    # ---- search ------------------------------------------------------------------------
    def _astar(self, s, ts: int, g, tg: int):
        """Corridor from ts to tg: list of (triangle, edge index entered by) or, when tg is
        unreachable, the corridor to the explored triangle nearest the goal."""
        mid, nbr = self._mid, self._nbr
        gx, gy = g
        best_g = {ts: 0.0}
        parent: dict[int, tuple[int, int]] = {}
        point = {ts: s}
        heap = [(math.hypot(s[0] - gx, s[1] - gy), 0.0, ts)]
        closed = set()
        nearest, nearest_d = ts, math.inf
        while heap:
            f, gc, t = heapq.heappop(heap)
            if t in closed:
                continue
            closed.add(t)
            if t == tg:
                nearest = tg
                break
            h = f - gc
            if h < nearest_d:
                nearest, nearest_d = t, h
            px, py = point[t]
            for k in range(3):
                n = nbr[t][k]
                if n < 0 or n in closed:
                    continue
                mx, my = mid[t][k]
                cost = gc + math.hypot(mx - px, my - py)
                if n == tg:
                    cost += math.hypot(gx - mx, gy - my)
                    hn = 0.0
                else:
                    hn = math.hypot(gx - mx, gy - my)
                if cost < best_g.get(n, math.inf):
                    best_g[n] = cost
                    parent[n] = (t, k)
                    point[n] = (mx, my)
                    heapq.heappush(heap, (cost + hn, cost, n))
        corridor = []
        t = nearest
        while t != ts:
            pt, k = parent[t]
            corridor.append((pt, k))
            t = pt
        corridor.reverse()
        return corridor, nearest, len(closed)

    def _funnel(self, s, g, corridor) -> list[tuple]:
        portals = [(s, s)]
        for t, k in corridor:
            tri = self._tri[t]
            right = self._v[tri[(k + 1) % 3]]
            left = self._v[tri[(k + 2) % 3]]
            portals.append((left, right))
        portals.append((g, g))
        path = [s]
        apex, pl, pr = s, s, s
        ai = li = ri = 0
        i = 1
        n = len(portals)
        while i < n:
            left, right = portals[i]
            if _triarea2(apex, pr, right) <= 0.0:
                if apex == pr or _triarea2(apex, pl, right) > 0.0:
                    pr, ri = right, i
                else:
                    path.append(pl)
                    apex, ai = pl, li
                    pl = pr = apex
                    li = ri = ai
                    i = ai + 1
                    continue
            if _triarea2(apex, pl, left) >= 0.0:
                if apex == pl or _triarea2(apex, pr, left) < 0.0:
                    pl, li = left, i
                else:
                    path.append(pr)
                    apex, ai = pr, ri
                    pl = pr = apex
                    li = ri = ai
                    i = ai + 1
                    continue
            i += 1
        if path[-1] != g:
            path.append(g)
        return path

    # ---- exact visibility-graph search -----------------------------------------------------
    def _sees(self, p, targets: np.ndarray) -> np.ndarray:
        if len(targets) == 0:
            return np.zeros(0, bool)
        seg = np.empty((len(targets), 2, 2))
        seg[:, 0] = p
        seg[:, 1] = targets
        return shapely.covers(self._region, shapely.linestrings(seg))

    def _tangent_idx(self, p) -> np.ndarray:
        d = self._nodes - p
        a = self._prev - self._nodes
        b = self._next - self._nodes
        ca = d[:, 0] * a[:, 1] - d[:, 1] * a[:, 0]
        cb = d[:, 0] * b[:, 1] - d[:, 1] * b[:, 0]
        return np.flatnonzero(ca * cb >= -1e-12)

    def _visibility_path(self, s, g) -> list[tuple] | None:
        """Shortest plan path s -> g, or None when g cannot be reached from s."""
        sp, gp = np.asarray(s, float), np.asarray(g, float)
        if self._sees(sp, gp[None])[0]:
            return [s, g]
        wg = self._tangent_idx(gp)
        wg = wg[self._sees(gp, self._nodes[wg])]
        if len(wg) == 0:
            return None
        dg = np.linalg.norm(self._nodes[wg] - gp, axis=1)
        vs = self._tangent_idx(sp)
        if len(vs) == 0:
            return None
        total = self._dist[np.ix_(vs, wg)] + dg[None, :]
        best_w = total.argmin(axis=1)
        f = np.linalg.norm(self._nodes[vs] - sp, axis=1) + total[np.arange(len(vs)), best_w]
        order = np.argsort(f)
        order = order[np.isfinite(f[order])]
        # The start's corners in order of the best length through them: the first one the
        # start sees gives the optimum. Tested in small batches: usually the first batch.
        batch = 8
        for k in range(0, len(order), batch):
            cand = order[k : k + batch]
            seen = self._sees(sp, self._nodes[vs[cand]])
            if seen.any():
                c = cand[int(np.argmax(seen))]
                v, w = int(vs[c]), int(wg[best_w[c]])
                chain = [w]
                while chain[-1] != v:
                    chain.append(int(self._pred[v, chain[-1]]))
                chain.reverse()
                return [s, *(tuple(map(float, self._nodes[i])) for i in chain), g]
        return None

    def _part_of(self, p) -> int:
        pt = shapely.Point(p)
        d = [part.distance(pt) for part in self._parts]
        return int(np.argmin(d))

    def _closest_in_triangle(self, t: int, p):
        if self._inside(t, p):
            return p
        a, b, c = (self._v[i] for i in self._tri[t])
        cands = [
            _closest_on_segment(p, a, b),
            _closest_on_segment(p, b, c),
            _closest_on_segment(p, c, a),
        ]
        return min(cands, key=lambda q: math.dist(p, q))

    def route(self, start, goal, max_snap_m: float = 1.0) -> Route:
        """Shortest route between world points [x, y, z] (or plan points [x, z])."""
        s_plan = (start[0], start[2]) if len(start) == 3 else tuple(start)
        g_plan = (goal[0], goal[2]) if len(goal) == 3 else tuple(goal)
        s, ts, ds = self.snap(s_plan, max_snap_m, "start")
        g, tg, dg = self.snap(g_plan, max_snap_m, "goal")
        expanded = 0
        if self.method == "visibility":
            pts = self._visibility_path(s, g)
            partial = pts is None
            end = g
            if partial:
                # The goal's part of the floor is cut off: go to the nearest reachable point.
                part = self._parts[self._part_of(s)]
                end = tuple(shapely.shortest_line(shapely.Point(g), part).coords[1])
                end, _, _ = self.snap(end, 1e-3, "nearest reachable point")
                pts = self._visibility_path(s, end) or [s, end]
        else:
            if ts == tg:
                corridor, reached, expanded = [], tg, 1
            else:
                corridor, reached, expanded = self._astar(s, ts, g, tg)
            partial = reached != tg
            end = g if not partial else self._closest_in_triangle(reached, g)
            pts = self._funnel(s, end, corridor)
        # Drop repeated points (a start on a corner gives one).
        clean = [pts[0]]
        for q in pts[1:]:
            if math.dist(q, clean[-1]) > 1e-9:
                clean.append(q)
        if len(clean) == 1:
            clean.append(clean[0])
        length = sum(math.dist(a, b) for a, b in zip(clean, clean[1:], strict=False))
        reason = None
        if partial:
            reason = (
                f"the goal is not reachable from the start; the route ends "
                f"{math.dist(end, g):.2f} m from it, at the nearest reachable point"
            )
        return Route(
            path=[[float(x), 0.0, float(z)] for x, z in clean],
            length_m=length,
            partial=partial,
            reason=reason,
            snapped_m={"from": ds, "to": dg},
            triangles_expanded=expanded,
        )
