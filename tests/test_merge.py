"""Merge two maps built apart (issue 18), through the command line as an operator runs it:
the small scene's walk split between two contributors who both photographed the middle
stretch (each every other photo of it), each map built alone with the GCPs its photos
carry, then `indoornav merge`. And a merge of maps of two different places, refused.
Real pycolmap on rendered photos."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from contracts import mapstore
from contracts.storage import LocalStore

DATASETS = Path(__file__).resolve().parents[2] / "shared" / "datasets"
TUM = DATASETS / "tum-fr3-office" / "rgb"
TUM_CAMERA = "PINHOLE:535.4,539.2,320.1,247.6"
OVERLAP = range(18, 28)  # photos of the walk both contributors took (alternately)


def _cli(args, env):
    return subprocess.run(
        [sys.executable, "-m", "indoornav", *args],
        env=env, capture_output=True, text=True, timeout=900,
    )  # fmt: skip


def _part(scene: Path, names: list[str], d: Path, extra: str) -> tuple[Path, Path]:
    """A photo directory of `names` (links) and GCPs: the scene's among them outside the
    shared stretch (where a map is thin), and photo `extra` with its true camera centre
    (what a GCP measures), so that each map has three."""
    d.mkdir(parents=True)
    for n in names:
        os.symlink((scene / "images" / n).resolve(), d / n)
    rows = list(csv.reader((scene / "ground_truth" / "gcp.csv").open()))
    shared = {f"{i:04d}.jpg" for i in OVERLAP}
    keep = [r for r in rows[1:] if r[0] in names and r[0] not in shared]
    truth = {t["name"]: t["position"]
             for t in json.loads((scene / "ground_truth" / "images.json").read_text())}  # fmt: skip
    keep.append([extra, *(f"{v:.4f}" for v in truth[extra])])
    gcp = d.with_suffix(".csv")
    gcp.write_text("\n".join(",".join(r) for r in [rows[0], *keep]) + "\n")
    return d, gcp


@pytest.fixture(scope="module")
def two_maps(small_scene, tmp_path_factory):
    """Maps `west` (photos 0-17 and the even ones of 18-27) and `east` (the odd ones of
    18-27 and 28-45), built apart in one INDOORNAV_HOME: no photo in both."""
    tmp = tmp_path_factory.mktemp("merge")
    env = {**os.environ, "INDOORNAV_HOME": str(tmp / "home"), "RAY_AUTH_MODE": "disabled"}
    names = sorted(p.name for p in (small_scene / "images").iterdir())
    west = [n for i, n in enumerate(names) if i < OVERLAP.start or (i in OVERLAP and i % 2 == 0)]
    east = [n for i, n in enumerate(names) if i >= OVERLAP.stop or (i in OVERLAP and i % 2 == 1)]
    built = {}
    for map_id, part, extra in (("west", west, "0017.jpg"), ("east", east, "0044.jpg")):
        d, gcp = _part(small_scene, part, tmp / map_id, extra)
        r = _cli(["build", str(d), "--map", map_id, "--gcp", str(gcp), "--json"], env)
        assert r.returncode == 0, r.stderr[-3000:]
        built[map_id] = s = json.loads(r.stdout)
        assert s["metric"] and s["photos_registered"] >= 0.9 * len(part), s
    return env, tmp, built, len(names)


@pytest.mark.slow
def test_merge_joins_two_maps_built_apart(two_maps, small_scene):
    env, tmp, built, n = two_maps
    r = _cli(["merge", "west", "east", "--into", "both", "--json"], env)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads(r.stdout)
    m = s["merge"]
    assert m["registered_b"] == built["east"]["photos_registered"]
    assert m["joined_b"] == m["registered_b"] and m["renamed"] == {}
    assert s["version"] == "0001" and s["photos_given"] == n
    assert s["photos_registered"] >= 0.97 * n and s["fragments"] == 1 and s["metric"]
    assert s["merged_from"] == {"west": "0001", "east": "0001"}
    assert m["gcps_a"] == 3 and m["gcps_b"] == 3
    assert s["navigation"].get("available", True) is not False, s["navigation"]
    # One frame, in metres: the merged model's cameras against the rendered truth.
    r = _cli(["export", "both", "--model", str(tmp / "model"), "--json"], env)
    assert r.returncode == 0, r.stderr[-2000:]
    import pycolmap

    from pipeline.mapping.georef import camera_centres

    truth = {d["name"]: np.array(d["position"])
             for d in json.loads((small_scene / "ground_truth" / "images.json").read_text())}  # fmt: skip
    got = camera_centres(pycolmap.Reconstruction(tmp / "model"))
    err = [np.linalg.norm(got[k] - truth[k]) for k in got]
    assert len(err) == s["photos_registered"] and np.median(err) < 0.03, np.median(err)
    # Both maps' photos are the new map's (instruction photos and later grows read them).
    photos = list((tmp / "home" / "maps" / "both" / "photos").rglob("*.jpg"))
    assert len(photos) == n
    # It routes: the small scene's first route case.
    case = json.loads((small_scene / "ground_truth" / "routes.json").read_text())[0]
    frm, to = (",".join(str(v) for v in case[k]) for k in ("from", "to"))
    r = _cli(["route", "both", "--from", frm, "--to", to, "--json"], env)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout)["length_m"] > 0
    # The new map exists now: merging into it again is refused, nothing changes.
    r = _cli(["merge", "west", "east", "--into", "both"], env)
    assert r.returncode == 2 and "exists already" in r.stderr


@pytest.mark.slow
@pytest.mark.skipif(not TUM.is_dir(), reason="tum-fr3-office not available")
def test_merge_without_overlap_is_refused(two_maps):
    env, tmp, _, _ = two_maps
    r = _cli(["build", str(TUM), "--map", "office", "--camera", TUM_CAMERA, "--json"], env)
    assert r.returncode == 0, r.stderr[-2000:]
    r = _cli(["merge", "west", "office", "--into", "nowhere"], env)
    assert r.returncode == 2, r.stdout[-2000:]
    assert "merge refused: the maps share no overlap" in r.stderr, r.stderr[-2000:]
    home = tmp / "home" / "maps" / "nowhere"
    assert not (home / "CURRENT").exists()
    assert not [f for f in home.rglob("*") if f.is_file() and "photos" in f.parts]
    # Its expired lease and job result stay, but no map is listed for them.
    assert "nowhere" not in mapstore.map_ids(LocalStore(tmp / "home"))
    for bad, why in ((["west", "west"], "itself"), (["west", "never-built"], "no published")):
        r = _cli(["merge", *bad, "--into", "x"], env)
        assert r.returncode == 2 and why in r.stderr, r.stderr[-1000:]


def test_merge_api_checks_the_maps_and_queues_a_job(inproc_app, tmp_path):
    """POST /v1/maps/{map}/merge: operator only, both maps published, a new target; the
    job is queued (no worker reads this queue: its run is the command-line test's)."""
    op = {"Authorization": "Bearer dev-operator-token"}
    with inproc_app() as c:
        maps = tmp_path / "home" / "maps"
        for m in ("a", "b"):
            (maps / m).mkdir(parents=True)
            (maps / m / "CURRENT").write_text("0001")
        body = {"maps": ["a", "b"]}
        assert c.post("/v1/maps/ab/merge", json=body).status_code == 401
        up = {"Authorization": "Bearer dev-upload-token"}
        assert c.post("/v1/maps/ab/merge", json=body, headers=up).status_code == 403
        for bad, code in (({"maps": ["a", "a"]}, 422), ({"maps": ["a"]}, 422),
                          ({"maps": ["a", "zz"]}, 404), ({"maps": ["a", "b", "c"]}, 422)):  # fmt: skip
            r = c.post("/v1/maps/ab/merge", json=bad, headers=op)
            assert r.status_code == code, (bad, r.text)
        assert c.post("/v1/maps/a/merge", json=body, headers=op).status_code == 422
        (maps / "taken" / "photos" / "s1").mkdir(parents=True)
        (maps / "taken" / "photos" / "s1" / "p.jpg").write_bytes(b"x")
        r = c.post("/v1/maps/taken/merge", json=body, headers=op)
        assert r.status_code == 409 and "exists already" in r.json()["detail"]
        r = c.post("/v1/maps/ab/merge", json=body, headers=op)
        assert r.status_code == 202, r.text
        job = c.get(r.json()["job_url"], headers=op).json()
        assert job["kind"] == "merge" and job["map_id"] == "ab" and job["state"] == "queued"
