"""GEOS constrained Delaunay triangulations (pipeline/navigation/triangulate.py): the
navigation mesh's free space and the caps of extruded obstacles, checked on geometry."""

from __future__ import annotations

import time

import numpy as np
import pytest
import shapely
from shapely import affinity
from shapely.geometry import MultiPolygon, Polygon, box

from pipeline.navigation.navmesh import NavMeshParams, shrink_walkable
from pipeline.navigation.triangulate import cap_triangles, triangulate_free_space


def _signed_areas(V, T):
    a, b, c = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
    return (
        (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    ) / 2


def check_mesh(free, V, T, N, max_area=None):
    """Every property the navigation mesh relies on, from the geometry alone."""
    assert V.dtype == np.float64 and V.ndim == 2 and V.shape[1] == 2
    assert T.dtype == np.int64 and N.dtype == np.int64 and T.shape == N.shape == (len(T), 3)
    assert T.min() >= 0 and T.max() < len(V)
    area = _signed_areas(V, T)
    assert np.all(area > 0), "every triangle counter-clockwise, none flat"
    assert area.sum() == pytest.approx(free.area, rel=1e-9)
    if max_area is not None:
        assert area.max() <= max_area * (1 + 1e-12)
    polys = shapely.polygons(V[T])
    # Inside the free space, and no two overlapping (their union has the whole area).
    assert shapely.covers(free.buffer(1e-9), polys).all()
    assert shapely.union_all(polys).area == pytest.approx(free.area, rel=1e-9)

    # Edge k of triangle t runs from corner k+1 to corner k+2.
    u = T[:, [1, 2, 0]]
    v = T[:, [2, 0, 1]]
    edges = {}
    for t in range(len(T)):
        for k in range(3):
            edges.setdefault((min(u[t, k], v[t, k]), max(u[t, k], v[t, k])), []).append((t, k))
    # Every interior edge is shared by exactly two triangles, walking it both ways.
    assert all(len(s) <= 2 for s in edges.values())
    for t in range(len(T)):
        for k in range(3):
            n = N[t, k]
            e = (min(u[t, k], v[t, k]), max(u[t, k], v[t, k]))
            if n < 0:
                assert len(edges[e]) == 1
                continue
            assert len(edges[e]) == 2 and n != t
            (k2,) = [kk for tt, kk in edges[e] if tt == n]
            assert N[n, k2] == t, "neighbours are symmetric"
            assert (u[n, k2], v[n, k2]) == (v[t, k], u[t, k]), "shared edges run opposite ways"
    # No T-junction: the mesh's boundary is the free space's boundary, once, and no vertex
    # lies inside a boundary edge.
    wall = N < 0
    a, b = V[u[wall]], V[v[wall]]
    assert np.linalg.norm(b - a, axis=1).sum() == pytest.approx(free.length, rel=1e-6)
    segs = shapely.linestrings(np.stack([a, b], axis=1))
    assert shapely.covers(free.boundary.buffer(1e-9), segs).all()
    pi, si = shapely.STRtree(segs).query(shapely.points(V), predicate="dwithin", distance=1e-9)
    assert np.all((pi == u[wall][si]) | (pi == v[wall][si]))


@pytest.fixture
def concave_with_holes() -> Polygon:
    """A U-shaped room (concave) with a rotated square, a disc, an L-shaped hole and a
    square touching nothing, oriented as shrink_walkable leaves it."""
    room = Polygon([(0, 0), (12, 0), (12, 8), (8, 8), (8, 3), (4, 3), (4, 8), (0, 8)])
    holes = [
        affinity.rotate(box(1, 1, 2.2, 2.2), 30),
        shapely.Point(10, 5).buffer(0.8, quad_segs=8),
        Polygon([(5, 0.5), (7.5, 0.5), (7.5, 1.0), (5.5, 1.0), (5.5, 2.2), (5, 2.2)]),
        box(1.5, 5, 2.5, 6.5),
    ]
    free = room.difference(shapely.union_all(holes))
    assert isinstance(free, Polygon) and len(free.interiors) == 4
    return shapely.orient_polygons(free)


@pytest.mark.parametrize("max_area", [1.0, 0.3, 0.05])
def test_free_space_mesh_is_exact(concave_with_holes, max_area):
    free = concave_with_holes
    V, T, N = triangulate_free_space(free, max_area)
    check_mesh(free, V, T, N, max_area)


def test_without_area_limit_no_vertex_is_added(concave_with_holes):
    free = concave_with_holes
    V, T, N = triangulate_free_space(free, None)
    check_mesh(free, V, T, N)
    ring_xy = {tuple(p) for p in shapely.get_coordinates(free).tolist()}
    assert {tuple(p) for p in V.tolist()} == ring_xy
    # A polygon with n vertices and h holes: n + 2h - 2 triangles.
    n = len(ring_xy)
    assert len(T) == n + 2 * len(free.interiors) - 2


def test_multipolygon_of_separate_rooms():
    a = box(0, 0, 5, 4).difference(box(2, 1, 3, 3))
    b = affinity.rotate(box(7, 0, 10, 6), 12).difference(shapely.Point(8.5, 3).buffer(0.5))
    free = MultiPolygon([shapely.orient_polygons(a), shapely.orient_polygons(b)])
    V, T, N = triangulate_free_space(free, 0.5)
    check_mesh(free, V, T, N, 0.5)


def test_shared_cut_vertices_are_joined():
    """Two pieces whose common edge only one of them splits (a T-junction) are joined:
    the other side's edge is split at that vertex, also when it is a hair off the edge."""
    left = box(0, 0, 1, 1)
    for off in (0.0, 1e-10):
        right = Polygon([(1, 0), (2, 0), (2, 1), (1, 1), (1 + off, 0.5)])
        V, T, N = triangulate_free_space(MultiPolygon([left, right]), None)
        area = _signed_areas(V, T)
        # The left side, split at the right side's vertex, fills the notch there.
        assert np.all(area > 0) and area.sum() == pytest.approx(2.0, abs=1e-12)
        wall = N < 0
        u, v = T[:, [1, 2, 0]][wall], T[:, [2, 0, 1]][wall]
        assert np.linalg.norm(V[u] - V[v], axis=1).sum() == pytest.approx(6.0, abs=1e-9)
        # Triangles on both sides of x = 1 are neighbours across it.
        cx = V[T].mean(axis=1)[:, 0]
        assert any((cx[t] < 1) != (cx[n] < 1) for t in range(len(T)) for n in N[t] if n >= 0)


def _room_with_obstacles(seed: int, width=25.0, depth=13.0, n=30):
    rng = np.random.default_rng(seed)
    obstacles = []
    for _ in range(n):
        c = rng.uniform([0, 0], [width, depth])
        w, h = rng.uniform(0.3, 2.0, 2)
        o = box(c[0] - w / 2, c[1] - h / 2, c[0] + w / 2, c[1] + h / 2)
        if rng.random() < 0.4:
            o = affinity.rotate(o, rng.uniform(0, 180))
        obstacles.append(o)
    walk = box(0, 0, width, depth).difference(shapely.union_all(obstacles))
    return shrink_walkable(walk, NavMeshParams())


@pytest.mark.parametrize("seed", range(6))
def test_rooms_with_obstacles(seed):
    free = _room_with_obstacles(seed, width=8 + 3 * seed, depth=6 + seed, n=5 * seed + 3)
    V, T, N = triangulate_free_space(free, 1.0)
    check_mesh(free, V, T, N, 1.0)


def test_library_sized_room_is_fast():
    free = _room_with_obstacles(42)
    assert len(free.geoms[0].interiors) >= 10
    triangulate_free_space(free, 1.0)  # warm up
    t0 = time.perf_counter()
    V, T, N = triangulate_free_space(free, 1.0)
    assert time.perf_counter() - t0 < 0.5
    check_mesh(free, V, T, N, 1.0)


def test_bad_area_limit_and_empty_space():
    with pytest.raises(ValueError, match="max_area_m2"):
        triangulate_free_space(box(0, 0, 1, 1), 0.0)
    V, T, N = triangulate_free_space(MultiPolygon(), 1.0)
    assert V.shape == (0, 2) and T.shape == N.shape == (0, 3)


# --- caps -------------------------------------------------------------------------------------

L_RING = np.array([(0, 0), (3, 0), (3, 1), (1, 1), (1, 2.5), (0, 2.5)], float)
U_RING = np.array([(0, 0), (3, 0), (3, 2), (2.2, 2), (2.2, 0.6), (0.8, 0.6), (0.8, 2), (0, 2)])


@pytest.mark.parametrize("ring", [L_RING, U_RING, L_RING[::-1], U_RING[::-1] + 0.37])
def test_caps_cover_the_outline(ring):
    tris = cap_triangles(ring)
    poly = Polygon(ring)
    assert tris.dtype == np.int64 and tris.shape == (len(ring) - 2, 3)
    assert set(tris.ravel().tolist()) == set(range(len(ring)))
    area = _signed_areas(ring, tris)
    assert np.all(area > 0)  # counter-clockwise whatever the ring's orientation
    assert area.sum() == pytest.approx(poly.area, rel=1e-12)
    cells = shapely.polygons(ring[tris])
    assert shapely.covers(poly.buffer(1e-12), cells).all()
    assert shapely.union_all(cells).symmetric_difference(poly).area < 1e-12


def test_caps_face_out_of_an_extruded_obstacle():
    """As obstacles_obj writes them, on a ring oriented by shapely.orient_polygons: plan
    (x, z) -> (x, y, z); top `f n+a n+c n+b` faces +y, bottom `f a b c` faces -y."""
    poly = shapely.orient_polygons(Polygon(U_RING[::-1]))
    ring = np.asarray(poly.exterior.coords)[:-1]
    n = len(ring)
    xyz = np.concatenate([np.c_[ring[:, 0], np.zeros(n), ring[:, 1]],
                          np.c_[ring[:, 0], np.full(n, 2.0), ring[:, 1]]])  # fmt: skip
    for a, b, c in cap_triangles(ring):
        top = np.cross(xyz[n + c] - xyz[n + a], xyz[n + b] - xyz[n + a])
        bottom = np.cross(xyz[b] - xyz[a], xyz[c] - xyz[a])
        assert top[1] > 0 and bottom[1] < 0


def test_caps_reject_bad_rings():
    with pytest.raises(ValueError, match="repeats a vertex"):
        cap_triangles(np.vstack([L_RING, L_RING[:1]]))  # closed ring
    with pytest.raises(ValueError):
        cap_triangles(L_RING[:2])
    with pytest.raises(ValueError, match="cannot triangulate"):
        cap_triangles(np.array([(0, 0), (1, 1), (1, 0), (0, 1)], float))  # a bow tie
