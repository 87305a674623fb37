"""Constrained Delaunay triangulations through GEOS (`shapely.constrained_delaunay_triangles`).

Pure functions over numpy arrays and shapely geometries:

- `cap_triangles(ring)`: the triangles of a simple polygon ring, as indices into the ring
  (no vertex added): the caps of an extruded obstacle outline.
- `triangulate_free_space(free, max_area_m2)`: a triangle mesh of the free space with
  adjacency, for the navigation mesh.

GEOS adds no Steiner points (Shewchuk's Triangle, used before, refined with them; its
licence forbids commercial distribution). Triangle size is bounded instead by cutting the
free space along a lattice of equilateral triangles of area `max_area_m2` (no triangle
inside one is larger), triangulating every piece, and merging the pieces' vertices. Where
pieces meet, both carry the same vertices (the lattice points and the crossings of the
free space's boundary with the lattice lines); a vertex that only one side has (a
rounding difference, a dropped degenerate triangle) is inserted into the other side's
edge, so the mesh has no T-junctions.

Why equilateral cells and not squares (of side sqrt(2 * max_area_m2)):
the funnel router's A* runs over edge midpoints, and the square grid's diagonals all lean
one way. On full-1's free space, 2000 random pairs, funnel length / exact length: squares
mean 1.0104, p99 1.106, 1.3% of pairs over 1.10; this lattice mean 1.0057, p99 1.054,
0.05% over 1.10; Triangle's quality mesh (pnq20a1) mean 1.0065, p99 1.038, 0.05%.
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely.errors import GEOSException
from shapely.geometry import MultiPolygon, Polygon


def _triangle_coords(geoms) -> np.ndarray:
    """(T, 3, 2) corners of every triangle in GEOS's output (collections of triangles)."""
    parts = shapely.get_parts(np.atleast_1d(geoms))
    parts = parts[shapely.get_type_id(parts) == 3]  # polygons only
    if len(parts) == 0:
        return np.zeros((0, 3, 2))
    ring = shapely.get_exterior_ring(parts)
    if not np.all(shapely.get_num_coordinates(ring) == 4):
        raise ValueError("GEOS returned a polygon that is not a triangle")
    return shapely.get_coordinates(ring).reshape(-1, 4, 2)[:, :3]


def _cross(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Twice the signed area of triangles (a, b, c): > 0 when counter-clockwise."""
    return (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (
        c[..., 0] - a[..., 0]
    )


def cap_triangles(ring: np.ndarray) -> np.ndarray:
    """(K, 3) indices into `ring` of a constrained Delaunay triangulation of the simple
    polygon it outlines; counter-clockwise in the ring's coordinates whatever the ring's
    orientation. `ring` is (N, 2), without the closing vertex. No vertex is added: K = N - 2.

    GEOS's output coordinates are mapped back to ring vertices exactly. A ring with
    repeated vertices, one GEOS cannot triangulate (self-intersecting, all collinear), or
    a triangle corner that is not a ring vertex is a ValueError."""
    ring = np.asarray(ring, dtype=float)
    if ring.ndim != 2 or ring.shape[1] != 2 or len(ring) < 3:
        raise ValueError(f"a ring needs (N >= 3, 2) coordinates, got shape {ring.shape}")
    index = {(x, y): i for i, (x, y) in enumerate(ring.tolist())}
    if len(index) != len(ring):
        raise ValueError("the ring repeats a vertex (drop the closing one)")
    try:
        xy = _triangle_coords(shapely.constrained_delaunay_triangles(Polygon(ring)))
    except GEOSException as e:
        raise ValueError(f"GEOS cannot triangulate this ring: {e}") from None
    try:
        tris = np.array(
            [[index[(x, y)] for x, y in corners] for corners in xy.tolist()], dtype=np.int64
        ).reshape(-1, 3)
    except KeyError as e:
        raise ValueError(f"triangle corner {e.args[0]} is not a ring vertex") from None
    cw = _cross(*(ring[tris[:, k]] for k in range(3))) < 0
    tris[cw] = tris[cw][:, [0, 2, 1]]
    return tris


# --- free space ----------------------------------------------------------------------------


def _polygons(geoms) -> np.ndarray:
    """Every non-empty polygon in an array of (multi)polygons and collections."""
    geoms = np.atleast_1d(geoms)
    while True:
        geoms = geoms[~shapely.is_empty(geoms)]
        multi = shapely.get_type_id(geoms) >= 4
        if not multi.any():
            break
        geoms = np.concatenate([geoms[~multi], shapely.get_parts(geoms[multi])])
    return geoms[shapely.get_type_id(geoms) == 3]


_S3 = float(np.sqrt(3.0))
# Unit normals of the three families of lattice lines (horizontal, +60 and -60 degrees).
_NORMALS = np.array([[0.0, 1.0], [_S3 / 2, -0.5], [_S3 / 2, 0.5]])


def lattice_side(max_area_m2: float) -> float:
    """Side (m) of the equilateral lattice triangle of area `max_area_m2`."""
    return float(np.sqrt(4.0 * max_area_m2 / _S3))


def lattice_origins(free, side_m: float, n: int = 16) -> list[tuple[float, float]]:
    """Up to `n` lattice origins (x, y) for `lattice_pieces`, best first: the lattice lines
    keep as far as they can from the free space's vertices, so that the cuts cross its
    edges cleanly (a vertex on a cut, or a wall a hair from one, makes sliver pieces)."""
    h = side_m * _S3 / 2
    xy = shapely.get_coordinates(free)
    k = np.arange(n) + 0.5
    g = 1.324717957244746  # plastic number: a well spread 2-D sequence, no round numbers
    frac = np.stack([(k / g) % 1.0, (k / g**2) % 1.0], axis=1)
    origins = xy.min(axis=0) - frac * [side_m, h]
    # Every family of lattice lines is spaced h apart along its normal.
    r = np.einsum("onk,fk->onf", xy[None] - origins[:, None], _NORMALS) % h
    clearance = np.minimum(r, h - r).min(axis=(1, 2))
    return [(float(x), float(y)) for x, y in origins[np.argsort(-clearance, kind="stable")]]


def lattice_cells(bounds, side_m: float, origin: tuple[float, float]) -> np.ndarray:
    """(C, 3, 2) corners of the equilateral lattice triangles (side `side_m`, a lattice
    point at `origin`, one side horizontal) that cover `bounds` (x0, y0, x1, y1). Corners
    shared by neighbouring cells are bit-identical."""
    h = side_m * _S3 / 2
    x0, y0, x1, y1 = bounds
    j = np.arange(int(np.floor((y0 - origin[1]) / h)), int(np.floor((y1 - origin[1]) / h)) + 2)
    i = np.arange(int(np.floor((x0 - origin[0]) / side_m)) - 1, int((x1 - origin[0]) // side_m) + 2)
    # Lattice points, row by row: odd rows shifted by half a side.
    px = origin[0] + (i[None, :] + (j[:, None] % 2) / 2) * side_m
    py = np.broadcast_to((origin[1] + j * h)[:, None], px.shape)
    pts = np.stack([px, py], axis=-1)  # (rows, cols, 2)
    bottom, top = pts[:-1], pts[1:]
    # Between two rows the points zigzag (the shifted row's points fall half-way): every
    # three consecutive points of the zigzag are a cell.
    even = (j[:-1] % 2 == 0)[:, None, None]
    zig = np.empty((len(bottom), 2 * len(i), 2))
    zig[:, 0::2] = np.where(even, bottom, top)
    zig[:, 1::2] = np.where(even, top, bottom)
    return np.stack([zig[:, :-2], zig[:, 1:-1], zig[:, 2:]], axis=2).reshape(-1, 3, 2)


def lattice_pieces(free, side_m: float, origin: tuple[float, float] | None = None) -> np.ndarray:
    """The polygons of `free` cut along an equilateral triangle lattice of side `side_m`
    (default origin: the first of `lattice_origins`)."""
    if origin is None:
        origin = lattice_origins(free, side_m)[0]
    cells = shapely.polygons(lattice_cells(free.bounds, side_m, origin))
    shapely.prepare(free)
    cells = cells[shapely.intersects(free, cells)]
    inside = shapely.contains_properly(free, cells)
    cut = shapely.intersection(free, cells[~inside])
    return _polygons(np.concatenate([cells[inside], cut]))


def _merge_vertices(xy: np.ndarray, snap_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 2), index (N,)) merging points that round to the same `snap_m` cell
    or lie within `snap_m` of each other across a cell border."""
    key = np.round(xy / snap_m).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inv = inv.ravel()
    verts = xy[first]  # an original coordinate, not the rounded one: walls stay exact
    # Two points a hair apart can still round to neighbouring cells: join those too.
    pts = shapely.points(verts)
    i, j = shapely.STRtree(pts).query(pts, predicate="dwithin", distance=snap_m)
    close = i < j
    if close.any():
        label = np.arange(len(verts))
        i, j = i[close], j[close]
        while True:  # connected components by label propagation
            m = np.minimum(label[i], label[j])
            new = label.copy()
            np.minimum.at(new, i, m)
            np.minimum.at(new, j, m)
            new = new[new]
            if np.array_equal(new, label):
                break
            label = new
        _, first2, lab = np.unique(label, return_index=True, return_inverse=True)
        verts = verts[first2]
        inv = lab.ravel()[inv]
    return verts, inv


def _half_edges(tris: np.ndarray):
    """Directed edge k of triangle t is (tris[t, k+1], tris[t, k+2]): opposite corner k."""
    u = tris[:, [1, 2, 0]].ravel()
    v = tris[:, [2, 0, 1]].ravel()
    return u, v


def _twins(tris: np.ndarray, n_verts: int) -> np.ndarray:
    """(T*3,) index of the opposite half-edge of each half-edge, -1 when there is none."""
    if len(tris) == 0:
        return np.zeros(0, np.int64)
    u, v = _half_edges(tris)
    key = u * n_verts + v
    order = np.argsort(key, kind="stable")
    skey = key[order]
    if np.any(skey[1:] == skey[:-1]):
        raise ValueError("the triangulation is not a manifold (an edge is used twice)")
    want = v * n_verts + u
    pos = np.minimum(np.searchsorted(skey, want), len(skey) - 1)
    return np.where(skey[pos] == want, order[pos], -1)


def _drop_degenerate(verts: np.ndarray, tris: np.ndarray, snap_m: float) -> np.ndarray:
    """Triangles with a repeated vertex, or no higher than `snap_m` (their corners are
    collinear), removed. The vertex a flat triangle had in the middle of its long edge
    is then a T-junction on the neighbour's side, which `_split_t_junctions` resolves."""
    a, b, c = (verts[tris[:, k]] for k in range(3))
    longest = np.maximum.reduce(
        [
            np.linalg.norm(b - a, axis=1),
            np.linalg.norm(c - b, axis=1),
            np.linalg.norm(a - c, axis=1),
        ]
    )
    height = np.abs(_cross(a, b, c)) / np.maximum(longest, 1e-300)
    distinct = (tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 2] != tris[:, 0])
    return tris[distinct & (height > snap_m)]


def _split_t_junctions(verts: np.ndarray, tris: np.ndarray, tol_m: float) -> np.ndarray | None:
    """Every triangle edge without a twin that has other mesh vertices on it (within
    `tol_m`) split at those vertices, fanning from the opposite corner; None when there is
    none. One edge per triangle: call again until None."""
    twin = _twins(tris, len(verts))
    open_he = np.flatnonzero(twin < 0)
    if len(open_he) == 0:
        return None
    u, v = _half_edges(tris)
    eu, ev = u[open_he], v[open_he]
    cand = np.unique(np.r_[eu, ev])
    segs = shapely.linestrings(np.stack([verts[eu], verts[ev]], axis=1))
    pi, si = shapely.STRtree(segs).query(
        shapely.points(verts[cand]), predicate="dwithin", distance=tol_m
    )
    w = cand[pi]
    a, b = verts[eu[si]], verts[ev[si]]
    d = b - a
    L2 = np.einsum("ij,ij->i", d, d)
    t = np.einsum("ij,ij->i", verts[w] - a, d) / L2
    off = np.abs(_cross(a, b, verts[w])) / np.sqrt(L2)
    ok = (w != eu[si]) & (w != ev[si]) & (t * np.sqrt(L2) > tol_m)
    ok &= ((1 - t) * np.sqrt(L2) > tol_m) & (off <= tol_m)
    if not ok.any():
        return None
    he, w, t = open_he[si[ok]], w[ok], t[ok]
    # One edge per triangle per round: a triangle with junctions on two edges gets
    # the second one in the next round, on the triangle its first split produced.
    uh = np.unique(he)
    _, first = np.unique(uh // 3, return_index=True)
    chosen = np.isin(he, uh[first])
    tri_of = he // 3
    he, w, t, tri_of = he[chosen], w[chosen], t[chosen], tri_of[chosen]
    keep = np.ones(len(tris), bool)
    keep[tri_of] = False
    new = []
    for h in np.unique(he):
        tt, k = int(h // 3), int(h % 3)
        sel = he == h
        mids = w[sel][np.argsort(t[sel])]
        opp, p, q = tris[tt, k], tris[tt, (k + 1) % 3], tris[tt, (k + 2) % 3]
        chain = [p, *mids.tolist(), q]
        new.extend([opp, chain[i], chain[i + 1]] for i in range(len(chain) - 1))
    return np.concatenate([tris[keep], np.array(new, dtype=np.int64).reshape(-1, 3)])


def _mesh(pieces: np.ndarray, snap_m: float, max_rounds: int):
    """(vertices, CCW triangles) of the pieces' triangulations merged into one mesh."""
    xy = _triangle_coords(shapely.constrained_delaunay_triangles(pieces))
    verts, idx = _merge_vertices(xy.reshape(-1, 2), snap_m)
    tris = idx.reshape(-1, 3).astype(np.int64)
    cw = _cross(*(verts[tris[:, k]] for k in range(3))) < 0
    tris[cw] = tris[cw][:, [0, 2, 1]]
    for _ in range(max_rounds):
        tris = _drop_degenerate(verts, tris, snap_m)
        split = _split_t_junctions(verts, tris, tol_m=2 * snap_m)
        if split is None:
            break
        tris = split
    else:
        raise ValueError(f"T-junctions remain after {max_rounds} rounds of splitting")
    # Vertices no triangle uses any more (merged away, or only in dropped triangles) out.
    used = np.zeros(len(verts), bool)
    used[tris.ravel()] = True
    remap = np.cumsum(used) - 1
    return verts[used], remap[tris].astype(np.int64)


def open_edges(tris: np.ndarray, n_verts: int) -> np.ndarray:
    """(E, 2) vertex pairs of the edges only one triangle has: the mesh's boundary."""
    u, v = _half_edges(tris)
    lone = _twins(tris, n_verts) < 0
    return np.stack([u[lone], v[lone]], axis=1)


def _cracks(free, verts: np.ndarray, tris: np.ndarray, tol_m: float) -> int:
    """How many of the mesh's boundary edges are not on the free space's boundary."""
    e = open_edges(tris, len(verts))
    if len(e) == 0:
        return 0
    boundary = shapely.boundary(free)
    shapely.prepare(boundary)
    mid = shapely.points((verts[e[:, 0]] + verts[e[:, 1]]) / 2)
    return int((~shapely.dwithin(boundary, mid, tol_m)).sum())


def triangulate_free_space(
    free: MultiPolygon | Polygon,
    max_area_m2: float | None,
    snap_m: float = 1e-9,
    max_rounds: int = 8,
    attempts: int = 3,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices (V, 2) float, triangles (T, 3) int64 counter-clockwise, neighbors (T, 3)
    int64) of a constrained Delaunay triangulation of `free`.

    `neighbors[t, k]` is the triangle across the edge opposite corner k (the edge from
    corner k+1 to corner k+2), or -1 at a wall. With `max_area_m2` no triangle is larger
    than that (m^2): the free space is cut along a lattice of equilateral triangles of
    that area and every piece triangulated on its own; None triangulates each polygon
    whole. Vertices closer than `snap_m` (m) are one vertex; triangles no higher than
    `snap_m` are dropped and their middle vertex inserted into the neighbouring edge.

    The result is checked: every boundary edge of the mesh lies on the free space's
    boundary (no crack where pieces failed to meet) and splitting ends within
    `max_rounds`. If not, the next of `attempts` lattice origins is tried (a cut through a
    vertex), then 10 and 100 times `snap_m` (vertices of `free` itself a few `snap_m`
    apart); then ValueError."""
    if max_area_m2 is not None and not max_area_m2 > 0:
        raise ValueError(f"max_area_m2 must be > 0 or None, got {max_area_m2}")
    if len(_polygons(free)) == 0:
        return np.zeros((0, 2)), np.zeros((0, 3), np.int64), np.zeros((0, 3), np.int64)
    if max_area_m2 is None:
        tries = [(None, snap_m), (None, 10 * snap_m), (None, 100 * snap_m)]
    else:
        side = lattice_side(max_area_m2)
        origins = lattice_origins(free, side)[: max(1, attempts)]
        tries = [(o, snap_m) for o in origins] + [(origins[0], 10 * snap_m)]
        tries.append((origins[0], 100 * snap_m))
    why, pieces, last_origin = "", None, ()
    for origin, snap in tries:
        if pieces is None or origin != last_origin:
            pieces = _polygons(free) if origin is None else lattice_pieces(free, side, origin)
            last_origin = origin
        try:
            verts, tris = _mesh(pieces, snap, max_rounds)
        except (ValueError, GEOSException) as e:
            why = str(e)
            continue
        bad = _cracks(free, verts, tris, tol_m=1000 * snap)
        if bad:
            why = f"{bad} boundary edges of the mesh are not on the free space's boundary"
            continue
        twin = _twins(tris, len(verts))
        nbrs = np.where(twin >= 0, twin // 3, -1).reshape(-1, 3).astype(np.int64)
        return verts, tris, nbrs
    raise ValueError(f"the free space could not be triangulated: {why}")
