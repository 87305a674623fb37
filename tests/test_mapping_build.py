"""Map building end to end on real photos, with real pycolmap runs on a real local Ray.

One build of the small scene's first half (with a corrupt file, an unrelated photo and a
GCP file with one bad control point), grown with the second half; a grow that does not
connect; the command line on the TUM office photos; the virtual gallery against its
ground truth. The rendered scene is reused from data/scenes (tests/conftest.py).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from contracts import mapstore
from contracts.storage import LocalStore
from pipeline import mapbundle
from pipeline.mapping import BuildOptions, GrowError, build_map, grow_map
from pipeline.mapping.georef import camera_centres, umeyama

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
DATASETS = ROOT.parent / "shared" / "datasets"
TUM = DATASETS / "tum-fr3-office" / "rgb"
GALLERY = DATASETS / "virtual-gallery"
TUM_CAMERA = "PINHOLE:535.4,539.2,320.1,247.6"

HALF = 25  # photos of the small scene's walk in the first build
BAD_GCP = "0012.jpg"


def _link(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    os.symlink(src.resolve(), dst)


def _truth(scene: Path) -> dict[str, np.ndarray]:
    images = json.loads((scene / "ground_truth" / "images.json").read_text())
    return {d["name"]: np.array(d["position"]) for d in images}


@pytest.fixture(scope="module")
def half_set(small_scene, tmp_path_factory):
    """First half of the walk + a truncated JPEG + a photo of another place, and a GCP file
    of five true camera centres, one of them 1.2 m off."""
    d = tmp_path_factory.mktemp("half")
    photos = sorted((small_scene / "images").iterdir())
    for p in photos[:HALF]:
        _link(p, d / "photos" / p.name)
    first = photos[0].read_bytes()
    (d / "photos" / "0010b.jpg").write_bytes(first[: len(first) // 3])  # truncated
    if TUM.is_dir():
        _link(sorted(TUM.iterdir())[0], d / "photos" / "0017b.png")
    else:  # a photo of nothing in the room: smooth noise
        from PIL import Image

        rng = np.random.default_rng(0)
        img = rng.integers(0, 255, (60, 80, 3), dtype=np.uint8)
        Image.fromarray(img).resize((640, 480)).save(d / "photos" / "0017b.png")
    truth = _truth(small_scene)
    rows = ["image,x,y,z"]
    for name in ["0002.jpg", "0007.jpg", BAD_GCP, "0018.jpg", "0023.jpg"]:
        x, y, z = truth[name] + (np.array([1.2, 0.0, -0.4]) if name == BAD_GCP else 0.0)
        rows.append(f"{name},{x:.4f},{y:.4f},{z:.4f}")
    (d / "gcp.csv").write_text("\n".join(rows) + "\n")
    rest = d / "rest"
    for p in photos[HALF:]:
        _link(p, rest / p.name)
    return d


@pytest.fixture(scope="module")
def half_map(ray_running, half_set, tmp_path_factory):
    out = tmp_path_factory.mktemp("maps") / "half"
    summary = build_map(half_set / "photos", out, gcp=half_set / "gcp.csv")
    return summary


def test_build_reports_the_corrupt_and_the_unrelated_photo(half_map):
    s = half_map
    assert s.photos_given == HALF + 2
    reasons = {f["name"]: f["reason"] for f in s.failures}
    assert reasons["0010b.jpg"].startswith("corrupt")
    assert reasons["0017b.png"].startswith("unregistered")
    assert s.photos_registered == HALF  # every photo of the room, nothing else
    assert s.fragments == 1
    assert s.metric
    b = mapbundle.load(s.bundle_dir)
    assert b.stats["photos_registered"] == HALF and b.stats["fragments"] == 1
    assert {f["name"] for f in b.failures} == {"0010b.jpg", "0017b.png"}
    assert set(b.report["timings_s"]) >= {"features", "matching", "mapping", "total"}
    states = {p["name"]: p["state"] for p in b.photos}
    assert states["0010b.jpg"] == "failed" and states["0000.jpg"] == "registered"
    assert b.retrieval().names == [p["name"] for p in b.photos if p["state"] != "failed"]
    try:
        import pipeline.localization.index  # noqa: F401
    except ImportError:
        pass
    else:  # the localisation index is part of the bundle once that module exists
        assert (b.index_dir / "index.npz").is_file()


def test_gcp_alignment_rejects_the_bad_control_point(half_map, small_scene):
    b = mapbundle.load(half_map.bundle_dir)
    geo = b.report["georeferencing"]
    assert geo["gcp_rejected"] == [BAD_GCP]
    assert len(geo["gcp_used"]) == 4
    # ... and says so where an operator reads the build's outcome.
    said = [w for w in b.report["warnings"] if "disagree with the model" in w]
    assert len(said) == 1 and "1 of 5 GCPs" in said[0] and BAD_GCP in said[0], said
    truth = _truth(small_scene)
    c = camera_centres(b.reconstruction())
    err = np.array([np.linalg.norm(c[n] - truth[n]) for n in c])
    # four GCPs along half a walk: a looser bound than the full scene's (bench: 2 cm / 5 cm)
    assert np.median(err) < 0.05 and np.percentile(err, 95) < 0.10


def test_bundle_publishes_and_fetches_through_the_store(half_map, tmp_path):
    store = LocalStore(tmp_path / "store")
    v = mapstore.publish(store, "lib", half_map.bundle_dir)
    assert mapstore.current(store, "lib") == v == "0001"
    got = mapbundle.load(mapstore.fetch(store, "lib", v, tmp_path / "fetched"))
    rec = got.reconstruction()
    assert rec.num_reg_images() == HALF
    assert (
        got.database_path.stat().st_size == Path(half_map.bundle_dir, "database.db").stat().st_size
    )


def test_grow_with_the_second_half(half_map, half_set, small_scene, tmp_path):
    s = grow_map(half_map.bundle_dir, half_set / "rest", tmp_path / "grown")
    n_rest = len(list((half_set / "rest").iterdir()))
    assert s.registered_new >= 0.95 * n_rest
    assert s.photos_registered >= 0.95 * (HALF + n_rest)
    b = mapbundle.load(s.bundle_dir)
    assert b.metric and b.report["kind"] == "grow"
    # the old photos did not move: the grown map stays in the map's frame
    old = camera_centres(mapbundle.load(half_map.bundle_dir).reconstruction())
    new = camera_centres(b.reconstruction())
    moved = [np.linalg.norm(new[n] - old[n]) for n in old if n in new]
    assert np.median(moved) < 0.02
    truth = _truth(small_scene)
    err = [np.linalg.norm(new[n] - truth[n]) for n in new]
    assert np.median(err) < 0.03
    # the old photos were not matched against each other again
    assert b.report["pairs_new_new"] > 0 and b.report["pairs_new_map"] > 0


def test_grow_that_does_not_connect_is_refused(half_map, tmp_path):
    if not TUM.is_dir():
        pytest.skip("tum-fr3-office not available")
    before = sorted(p.name for p in Path(half_map.bundle_dir).rglob("*"))
    with pytest.raises(GrowError, match="does not connect|could be registered"):
        grow_map(half_map.bundle_dir, sorted(TUM.iterdir())[:8], tmp_path / "nope")
    assert not (tmp_path / "nope").exists()
    assert sorted(p.name for p in Path(half_map.bundle_dir).rglob("*")) == before


def _cli(args, env):
    return subprocess.run(
        [sys.executable, "-m", "indoornav", *args],
        env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip


@pytest.mark.skipif(not TUM.is_dir(), reason="tum-fr3-office not available")
def test_cli_build_and_export_on_the_tum_office(tmp_path):
    env = {**os.environ, "INDOORNAV_HOME": str(tmp_path / "home"), "RAY_AUTH_MODE": "disabled"}
    r = _cli(["build", str(TUM), "--map", "office", "--camera", TUM_CAMERA, "--json"], env)
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(r.stdout)
    assert s["version"] == "0001" and s["photos_given"] == 17
    assert s["photos_registered"] >= 16 and s["fragments"] == 1
    assert s["metric"] is False
    r = _cli(
        ["export", "office", "--model", str(tmp_path / "m"), "--cloud", str(tmp_path / "c.ply"),
         "--json"], env,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    import pycolmap

    rec = pycolmap.Reconstruction(tmp_path / "m")
    assert rec.num_reg_images() == s["photos_registered"]
    assert all(rec.image(i).name.endswith(".png") for i in rec.reg_image_ids())
    assert (tmp_path / "c.ply").read_bytes().startswith(b"ply")
    # bad input: a clear message and exit code 2
    r = _cli(["build", str(tmp_path / "none"), "--map", "office"], env)
    assert r.returncode == 2 and "not found" in r.stderr
    for cmd in ("grow", "refresh"):  # onto a map that was never built
        r = _cli([cmd, "never-built", str(TUM)], env)
        assert r.returncode == 2 and "no published version (build it first)" in r.stderr


def _gallery_truth() -> tuple[list[tuple[str, Path]], dict[str, np.ndarray]]:
    """Mapping photos of the gallery (named camera_k_rgb_N.jpg: the two cameras reuse file
    names) and their true camera centres from the rig trajectories."""
    from pipeline.geometry import matrix_from_quat

    sens = GALLERY / "mapping" / "sensors"

    def rows(name):
        for line in (sens / name).read_text().splitlines():
            if line.strip() and not line.startswith("#"):
                yield [x.strip() for x in line.split(",")]

    rig = {r[1]: (matrix_from_quat([float(x) for x in r[2:6]]), np.array(r[6:9], float))
           for r in rows("rigs.txt")}  # fmt: skip
    traj = {r[0]: (matrix_from_quat([float(x) for x in r[2:6]]), np.array(r[6:9], float))
            for r in rows("trajectories.txt")}  # fmt: skip
    photos, centres = [], {}
    for ts, cam, rel in rows("records_camera.txt"):
        name = f"{cam.replace('training_', '')}_{Path(rel).name}"
        R_rw, t_rw = traj[ts]  # rig_from_world
        R_cr, t_cr = rig[cam]  # camera_from_rig
        R, t = R_cr @ R_rw, R_cr @ t_rw + t_cr
        centres[name] = -R.T @ t
        photos.append((name, sens / "records_data" / rel))
    return photos, centres


@pytest.mark.skipif(not GALLERY.is_dir(), reason="virtual-gallery not available")
def test_virtual_gallery_camera_centres_match_ground_truth(ray_running, tmp_path):
    photos, truth = _gallery_truth()
    d = tmp_path / "photos"
    for name, p in photos:
        _link(p, d / name)
    s = build_map(d, tmp_path / "gallery", options=BuildOptions(localization_index=False))
    assert s.photos_registered >= 10 and s.fragments == 1
    c = camera_centres(mapbundle.load(s.bundle_dir).reconstruction())
    names = sorted(c)
    T = umeyama(np.array([c[n] for n in names]), np.array([truth[n] for n in names]))
    err = np.linalg.norm(
        T.apply(np.array([c[n] for n in names])) - [truth[n] for n in names], axis=1
    )
    assert np.median(err) < 0.05  # metres; the rig moves ~0.3 m between poses
