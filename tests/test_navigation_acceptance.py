"""Acceptance of the floor plan on a real reconstruction: the small rendered scene's photos,
SIFT features matched and triangulated by pycolmap from the true poses (`loc_small_bundle`,
~1 min once per session), every map point with the rays that saw it
(`observations_from_reconstruction`), against the scene's ground truth
(`ground_truth/floorplan.geojson`: every true obstacle by its label).

Coverage of an obstacle is the share of its true footprint that the plan does not leave
walkable; precision is the share of the plan's walkable area that is truly walkable.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Point, box, shape

from pipeline.navigation.build import (
    NavigationParams,
    Observations,
    observations_from_reconstruction,
)
from pipeline.navigation.floorplan import FloorplanParams, Rays, build_floorplan
from pipeline.navigation.navmesh import build_navmesh
from pipeline.navigation.route import Router


@pytest.fixture(scope="module")
def acc_obs(loc_small_bundle) -> Observations:
    import pycolmap

    rec = pycolmap.Reconstruction(str(loc_small_bundle / "model"))
    obs = observations_from_reconstruction(rec)
    assert len(obs.cameras) >= 40 and len(obs.points) > 5000  # measured 46 and 9880
    return obs


@pytest.fixture(scope="module")
def acc_truth(small_scene) -> dict:
    """label -> true footprint, plus "walkable" and "boundary"."""
    return _truth(small_scene)


def _truth(scene) -> dict:
    gt = json.loads((scene / "ground_truth" / "floorplan.geojson").read_text())
    out = {}
    for f in gt["features"]:
        props = f["properties"]
        out[props.get("label", props["kind"])] = shape(f["geometry"])
    return out


def _plan(obs: Observations):
    return build_floorplan(obs.points, obs.cameras, FloorplanParams(), rays=Rays.of(obs),
                           precise=NavigationParams().precise_mask(obs))  # fmt: skip


@pytest.fixture(scope="module")
def acc_plan(acc_obs):
    return _plan(acc_obs)


def _covered(fp, footprint) -> float:
    return 1.0 - fp.walkable.intersection(footprint).area / footprint.area


def _precision(fp, truth) -> float:
    return fp.walkable.intersection(truth["walkable"]).area / fp.walkable.area


def test_table_with_chairs_in_the_open_is_an_obstacle(acc_plan, acc_truth):
    fp = acc_plan
    # Measured: table_1 0.998, chair_1a 0.996, chair_1b 0.991; precision 0.989.
    for label in ("table_1", "chair_1a", "chair_1b"):
        assert _covered(fp, acc_truth[label]) >= 0.8, (label, fp.stats)
    assert _precision(fp, acc_truth) >= 0.97
    # The well-seen low cabinet against the south wall, for the test below: 1.000.
    assert _covered(fp, acc_truth["cabinet_1"]) >= 0.95
    assert fp.stats["free_space"]["rays"] > 10_000


def _sparse_cabinet(obs: Observations, footprint, keep: int = 5) -> Observations:
    """All but `keep` of the map points within 0.1 m (in plan) of the footprint gone, with
    their observations (the wall above the cabinet included: it is 0 m from it)."""
    d = shapely.distance(footprint, shapely.points(obs.points[:, [0, 2]]))
    near = np.flatnonzero(d <= 0.1)
    mask = np.ones(len(obs.points), bool)
    mask[near] = False
    mask[np.random.default_rng(0).choice(near, keep, replace=False)] = True
    return obs.subset(mask)


@pytest.mark.slow
def test_sparsely_seen_low_cabinet_island_is_an_obstacle(varied_bundle, varied_scene):
    """The varied room's island of two plain low cabinets (painted sides, one front each)
    is seen by 15 and 5 map points: no cluster forms, and without the rays both are
    walkable (measured: covered 0.000 / 0.000). The rays pass beside them low and over
    them high but never through them (FloorplanParams.shadow_*)."""
    import pycolmap

    obs = observations_from_reconstruction(pycolmap.Reconstruction(str(varied_bundle / "model")))
    truth = _truth(varied_scene)
    boxes = {
        b["label"]: b for b in json.loads((varied_scene / "ground_truth/boxes.json").read_text())
    }
    for label in ("cabinet_1", "cabinet_2"):
        lo, hi = np.array(boxes[label]["min"]) - 0.05, np.array(boxes[label]["max"]) + 0.05
        on = np.all((obs.points >= lo) & (obs.points <= hi), axis=1).sum()
        assert on <= 40, (label, on)  # sparsely seen: measured 15 and 5 points
    fp = _plan(obs)
    # Five builds of the same photos measured cabinet_1 0.93-0.95 and the lower cabinet_2
    # beside it 0.46 (four builds; 0.99 in one): it stands in cabinet_1's shadow, and
    # only rays from some photos pass low beside it. The island as a whole: 0.74 (0.96).
    # Walkable precision 0.979-0.985.
    island = truth["cabinet_1"].union(truth["cabinet_2"])
    assert _covered(fp, truth["cabinet_1"]) >= 0.8, round(_covered(fp, truth["cabinet_1"]), 3)
    assert _covered(fp, island) >= 0.6, round(_covered(fp, island), 3)
    assert _precision(fp, truth) >= 0.97
    # Without the rays neither is an obstacle (measured 0.000 / 0.000).
    m = NavigationParams().precise_mask(obs)
    vd = Rays.of(obs).view_dirs(obs.points, obs.cameras)[m]
    bare = build_floorplan(obs.points[m], obs.cameras, FloorplanParams(), view_dirs=vd)
    assert _covered(bare, island) < 0.3


def test_featureless_cabinet_against_a_wall_leaves_the_plan_precise(acc_obs, acc_truth):
    """A known limit, kept in view: a cabinet against a wall with its features removed (5
    of its 531 nearby points left) is mostly not found. Near walls rays seldom go low, so
    its shadow cannot be told from the floor's: solid_shadows' candidate over it lies
    0.18 m from the wall and fills about 0.62 < shadow_fill 0.75 of its rectangle; nor is
    it unknown (rays over it at 1.2-2.0 m count as seen below unknown_below_m = 2 m).
    Measured over 12 builds of the same photos: covered 0.002 in 10, 0.30 in 2; the strict
    xfail on its coverage that this test was failed one run of three here, so the
    coverage is not asserted either way. What must hold: the rest of the plan stays precise (measured
    0.986-0.991)."""
    cab = acc_truth["cabinet_1"]
    sub = _sparse_cabinet(acc_obs, cab)

    # The cabinet was well seen before (measured 531 points near it here, 491 on the CI
    # machine: the same photos give a slightly different cloud on another CPU) and 5 are left.
    def near(o):
        return int((shapely.distance(cab, shapely.points(o.points[:, [0, 2]])) <= 0.1).sum())

    assert near(acc_obs) >= 300 and near(sub) == 5
    fp = _plan(sub)
    assert _precision(fp, acc_truth) >= 0.97


def _never_seen(obs: Observations, region) -> Observations:
    """The map as if nobody had looked at `region` (plan): cameras standing in it, points
    in it, and every observation whose plan ray (camera centre -> point) crosses it are
    gone; track lengths and triangulation angles are those of the remaining rays, and
    points left with fewer than 2 rays go."""
    cam_xz, pt_xz = obs.cameras[:, [0, 2]], obs.points[:, [0, 2]]
    cam_in = shapely.contains_xy(region, cam_xz[:, 0], cam_xz[:, 1])
    pt_in = shapely.intersects_xy(region, pt_xz[:, 0], pt_xz[:, 1])
    segs = shapely.linestrings(np.stack([cam_xz[obs.obs_cam], pt_xz[obs.obs_point]], axis=1))
    keep = ~shapely.intersects(segs, region) & ~cam_in[obs.obs_cam] & ~pt_in[obs.obs_point]
    op, oc = obs.obs_point[keep], obs.obs_cam[keep]
    track = np.bincount(op, minlength=len(obs.points))
    pmask = track >= 2
    sel = pmask[op]
    op, oc = op[sel], oc[sel]
    u = obs.points[op] - obs.cameras[oc]
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    angle = np.zeros(len(obs.points))
    order = np.argsort(op, kind="stable")
    bounds = np.r_[0, np.flatnonzero(np.diff(op[order])) + 1, len(op)]
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        uu = u[order[a:b]]
        angle[op[order[a]]] = np.degrees(np.arccos(np.clip((uu @ uu.T).min(), -1.0, 1.0)))
    p_index = np.cumsum(pmask) - 1
    c_index = np.cumsum(~cam_in) - 1
    return Observations(obs.points[pmask], obs.error_px[pmask], track[pmask], angle[pmask],
                        obs.cameras[~cam_in], p_index[op], c_index[oc])  # fmt: skip


# The south-east corner: the loop's corner cameras stand in it, the full map saw it all.
CORNER = box(10.0, 0.0, 12.0, 2.0)
WEST, NORTH = (9.2, 0.5), (11.6, 3.3)  # on either side of it; the straight line crosses it


def test_never_seen_area_is_unknown_and_no_route_enters_it(acc_obs, acc_plan, acc_truth):
    assert acc_plan.unknown.intersection(CORNER).area < 0.05 * CORNER.area  # measured 0
    sub = _never_seen(acc_obs, CORNER)
    # Measured: 9880 -> 9461 points, 45426 -> 42322 observations, 2 of 46 cameras.
    assert len(sub.cameras) < len(acc_obs.cameras) and len(sub.obs_point) < len(acc_obs.obs_point)
    fp = _plan(sub)
    assert fp.unknown.intersection(CORNER).area >= 0.7 * CORNER.area  # measured 0.967
    # Not walkable: the walkable area reaches into it only along its edge (cells crossed
    # by rays just outside it, the 0.3 m around a camera 0.1 m from it): measured
    # 0.126 m^2, none of it 0.2 m in.
    assert fp.walkable.intersection(CORNER).area < 0.05 * CORNER.area
    assert fp.walkable.intersection(CORNER.buffer(-0.2)).area == 0
    assert _precision(fp, acc_truth) >= 0.97  # measured 0.986

    router = Router(build_navmesh(fp.walkable))
    assert all(fp.walkable.contains(Point(p)) for p in (WEST, NORTH))
    straight = LineString([WEST, NORTH])
    assert straight.intersection(fp.unknown).length > 0.5  # measured 1.06 m
    r = router.route(WEST, NORTH)
    assert not r.partial and r.snapped_m == {"from": 0.0, "to": 0.0}
    path = LineString(r.plan)
    assert not path.intersects(fp.unknown.buffer(-0.01))
    assert path.distance(fp.unknown) > 0.2  # about the agent radius: measured 0.239
    assert r.length_m > straight.length + 0.2  # measured 4.07 m against 3.69 m

    unknown = [f for f in fp.to_geojson()["features"] if f["properties"]["kind"] == "unknown"]
    assert len(unknown) == 1
    assert shape(unknown[0]["geometry"]).symmetric_difference(fp.unknown).area < 1e-6
    assert unknown[0]["properties"]["area_m2"] == pytest.approx(fp.unknown.area, abs=1e-3)


def test_without_rays_there_is_no_unknown_area(acc_obs, acc_truth):
    precise = NavigationParams().precise_mask(acc_obs)
    fp = build_floorplan(acc_obs.points[precise], acc_obs.cameras, FloorplanParams())
    assert fp.unknown.is_empty and "free_space" not in fp.stats
    kinds = [f["properties"]["kind"] for f in fp.to_geojson()["features"]]
    assert "unknown" not in kinds and kinds.count("walkable") == 1
    assert _precision(fp, acc_truth) >= 0.95  # measured 0.976
