"""Refresh (issue 18): the small scene's map, refreshed with the 48 photos a contributor
takes of its changed area (`scene generate --changed 2`: a cabinet and a desk moved, the
west wall's posters replaced). Real pycolmap on rendered photos: a build, a refresh, the
navigation of both, and the new state's query photos localised."""

from __future__ import annotations

import json

import numpy as np
import pytest
import shapely

from pipeline import mapbundle
from pipeline.geometry import Pose
from pipeline.scene.generate import generate_changed

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def changed(small_scene):
    out = small_scene / "changed-2"
    generate_changed(out, seed=1, size="small", changed=2)
    return out


@pytest.fixture(scope="module")
def maps(ray_running, small_scene, changed, tmp_path_factory):
    from pipeline.mapping import build_map
    from pipeline.mapping.refresh import refresh_map
    from pipeline.navigation.build import build_navigation

    d = tmp_path_factory.mktemp("refresh")
    base = build_map(
        small_scene / "images", d / "base", gcp=small_scene / "ground_truth" / "gcp.csv"
    )
    refreshed = refresh_map(base.bundle_dir, changed / "images", d / "refreshed")
    for b in (base, refreshed):
        build_navigation(b.bundle_dir)
    return mapbundle.load(base.bundle_dir), mapbundle.load(refreshed.bundle_dir)


def test_refresh_retires_what_the_new_photos_contradict(maps, changed):
    base, refreshed = maps
    changes = json.loads((changed / "ground_truth" / "changes.json").read_text())
    new_names = {
        im["name"] for im in json.loads((changed / "ground_truth" / "images.json").read_text())
    }
    rep = refreshed.report
    assert rep["kind"] == "refresh" and refreshed.manifest["kind"] == "refresh"
    ch = rep["change"]
    assert ch["points_retired"] > 0 and ch["points_looked_at"] <= ch["points_old"]
    rec = refreshed.reconstruction()
    names = {im.name for im in rec.images.values() if im.has_pose}
    assert len(names & new_names) >= 45  # measured 48 of 48
    assert rec.num_reg_frames() == len(names)
    # Where the retired points were, against the base map's points, by place: the two
    # places the furniture left (0.1 m around, 0.05-2 m high), the replaced wall, the rest.
    X = np.array([p.xyz for p in base.reconstruction().points3D.values()])
    R = np.array(ch["retired_xyz"]).reshape(-1, 3)
    (wall,) = changes[-1]["labels"]
    assert wall == "wall_west"

    def places(P: np.ndarray) -> list[np.ndarray]:
        low = (P[:, 1] > 0.05) & (P[:, 1] < 2.0)
        left = [low & shapely.contains_xy(shapely.box(*c["before"]).buffer(0.1), P[:, 0], P[:, 2])
                for c in changes if c.get("before")]  # fmt: skip
        on_wall = P[:, 0] < 0.15
        return [*left, on_wall, ~np.any(left, axis=0) & ~on_wall]

    share = [r.sum() / max(1, x.sum()) for r, x in zip(places(R), places(X), strict=True)]
    # Measured: 53% and 90% where the cabinet and the desk stood (near the cabinet, wall
    # points the new photos saw again stay), 79% of the replaced posters', 2.3% elsewhere.
    assert min(share[:2]) >= 0.4 and share[2] >= 0.5 and share[3] <= 0.06, share
    # Retired photos are named in photos.json with their reason and are in no model.
    states = {p["name"]: p for p in refreshed.photos}
    for name, why in ch["photos_retired"].items():
        assert states[name]["state"] == "retired" and states[name]["reason"] == why
        assert name not in names
    assert sum(p["state"] == "registered" for p in refreshed.photos) == len(names)


def test_the_refreshed_map_routes_and_localises_in_the_new_state(maps, changed):
    from pipeline.localization.localizer import Localizer, LocalizerConfig
    from pipeline.navigation.service import Navigation

    base, refreshed = maps
    changes = json.loads((changed / "ground_truth" / "changes.json").read_text())
    truth = json.loads((changed / "ground_truth" / "floorplan.geojson").read_text())
    new_obst = shapely.union_all([shapely.geometry.shape(f["geometry"]) for f in truth["features"]
                                  if f["properties"]["kind"] == "obstacle"])  # fmt: skip
    # Where the moved furniture stood and nothing stands now: the old map's plan has it
    # (measured 98% and 100% of it obstacle), the refreshed one much less (52% and 0%).
    freed = [shapely.box(*c["before"]).difference(new_obst.buffer(0.3))
             for c in changes if c.get("before")]  # fmt: skip

    def obstacle_share(b) -> float:
        nav = Navigation.load(b.root)
        area = sum(g.intersection(nav.boundary).area for g in freed)
        walk = sum(g.intersection(nav.boundary).intersection(nav.walkable).area for g in freed)
        return 1.0 - walk / area

    before, after = obstacle_share(base), obstacle_share(refreshed)
    assert before > 0.8 and after < 0.5 * before, (before, after)

    qs = json.loads((changed / "ground_truth" / "queries.json").read_text())
    placed = 0
    with Localizer(refreshed.root, "r", LocalizerConfig(workers=2)) as lz:
        for q in qs:
            a = lz.localize((changed / "queries" / q["name"]).read_bytes(), q["name"])
            if a["found"]:
                est, gt = Pose.from_json(a["cam_from_world"]), Pose.from_json(q["cam_from_world"])
                placed += float(np.linalg.norm(est.center - gt.center)) < 0.5
    assert placed >= 22, placed  # measured 24 of 24 (the old map: 22)


def test_a_second_refresh_keeps_what_the_first_retired(maps, small_scene, tmp_path):
    """Another visit to the changed area: what the first refresh retired stays retired
    (before, the next grow's mapper placed every such photo again), and old photos the
    new ones see again are retired as superseded, so the map does not keep every visit."""
    from pipeline.mapping.refresh import refresh_map

    _, refreshed = maps
    visit = small_scene / "changed-2-visit1"
    generate_changed(visit, seed=1, size="small", changed=2, visit=1)
    before = {p["name"]: p["state"] for p in refreshed.photos}
    s = refresh_map(refreshed.root, visit / "images", tmp_path / "again")
    again = mapbundle.load(s.bundle_dir)
    after = {p["name"]: p for p in again.photos}
    names = {im.name for im in again.reconstruction().images.values() if im.has_pose}
    for name, state in before.items():
        if state == "retired":
            assert after[name]["state"] == "retired" and name not in names, name
    assert all(n.startswith("v1-") for n in after if n not in before)
    # This visit retires photos too (earlier ones it sees again): the visits replace each
    # other instead of piling up.
    newly = {n for n, p in after.items() if p["state"] == "retired" and before.get(n) != "retired"}
    assert any("superseded" in after[n]["reason"] for n in newly), newly
    assert not names & newly
