"""Localisation against a real map of the small rendered scene (fixture loc_small_bundle),
and against virtual-gallery when ../shared/datasets is present: found with the true pose,
honest "not found" on negatives, concurrent queries, hot swap of the map version, no file
written per query, bad photos, the `indoornav localize` command."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline.geometry import Pose, rotation_error_deg
from pipeline.localization.localizer import Localizer, LocalizerConfig
from pipeline.localization.query import BadImage

ROOT = Path(__file__).resolve().parents[1]
GALLERY = ROOT.parent / "shared" / "datasets" / "virtual-gallery"
ANSWER_KEYS = {"found", "position", "cam_from_world", "heading_deg", "inliers", "map_version",
               "elapsed_ms"}  # fmt: skip


@pytest.fixture(scope="module")
def queries(small_scene) -> list[dict]:
    qs = json.loads((small_scene / "ground_truth" / "queries.json").read_text())
    for q in qs:
        q["bytes"] = (small_scene / "queries" / q["name"]).read_bytes()
    return qs


@pytest.fixture(scope="module")
def loc(loc_small_bundle):
    with Localizer(loc_small_bundle, "v1", LocalizerConfig(workers=2)) as lz:
        yield lz


def test_positives_found_with_true_pose_negatives_not_found(loc, queries):
    found_pos, errors = 0, []
    positives = [q for q in queries if q["positive"]]
    for q in queries:
        a = loc.localize(q["bytes"], q["name"])
        assert a["map_version"] == "v1" and set(a["stages_ms"]) >= {"sift", "total"}
        if not q["positive"]:
            assert not a["found"], f"false positive on {q['name']} ({q['variant']})"
            assert isinstance(a["reason"], str) and a["reason"]
            continue
        if not a["found"]:
            continue
        assert set(a) >= ANSWER_KEYS
        found_pos += 1
        est, gt = Pose.from_json(a["cam_from_world"]), Pose.from_json(q["cam_from_world"])
        errors.append(float(np.linalg.norm(est.center - gt.center)))
        assert np.allclose(a["position"], est.center, atol=1e-3)
        assert rotation_error_deg(est.R, gt.R) < 1.0, q["name"]
        assert abs((a["heading_deg"] - q["heading_deg"] + 180) % 360 - 180) < 1.0
    # The small scene has 15 positives; the benchmark holds the 95% figure on the full one.
    assert found_pos >= int(0.8 * len(positives)), f"{found_pos}/{len(positives)} found"
    assert np.median(errors) < 0.03 and max(errors) < 0.25


def test_bad_photo_is_a_clear_error_and_the_localizer_goes_on(loc, queries):
    with pytest.raises(BadImage, match="not a readable"):
        loc.localize(b"\xff\xd8\xff\xe0 truncated", "broken.jpg")
    with pytest.raises(BadImage):
        loc.localize(b"", "empty.jpg")
    assert loc.localize(queries[0]["bytes"])["found"]


def test_no_file_is_written_per_query(loc, loc_small_bundle, queries, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)

    def snapshot():
        return {str(p): p.stat().st_mtime_ns for p in loc_small_bundle.rglob("*") if p.is_file()}

    before = snapshot()
    for q in queries[:3]:
        loc.localize(q["bytes"], q["name"])
    assert snapshot() == before
    assert list(tmp_path.iterdir()) == []


def test_concurrent_queries_survive_a_map_swap(loc_small_bundle, queries):
    positives = [q for q in queries if q["variant"] in ("mapping", "lighting")]
    answers: list[dict] = []
    failures: list[BaseException] = []
    lock = threading.Lock()

    with Localizer(loc_small_bundle, "v1", LocalizerConfig(workers=2)) as lz:
        old_pids = [pid for pid, _ in lz.worker_memory()]

        def client(k: int) -> None:
            try:
                for j in range(4):
                    a = lz.localize(positives[(k + j) % len(positives)]["bytes"])
                    with lock:
                        answers.append(a)
            except BaseException as exc:  # any error is a dropped query
                failures.append(exc)

        threads = [threading.Thread(target=client, args=(k,)) for k in range(3)]
        for t in threads:
            t.start()
        time.sleep(0.3)
        lz.swap(loc_small_bundle, "v2")
        for t in threads:
            t.join(120)
        assert not failures, failures
        assert len(answers) == 12 and all(a["found"] for a in answers)
        assert {a["map_version"] for a in answers} <= {"v1", "v2"}
        after = lz.localize(positives[0]["bytes"])
        assert after["found"] and after["map_version"] == "v2"
        assert lz.map_version == "v2"
        # The old version's workers stop once its last query is done.
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and any(_alive(p) for p in old_pids):
            time.sleep(0.2)
        assert not any(_alive(p) for p in old_pids)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie is dead for our purpose.
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def test_cli_localize_json(loc_small_bundle, small_scene, tmp_path):
    from contracts import mapstore
    from contracts.storage import LocalStore

    home = tmp_path / "home"
    version = mapstore.publish(LocalStore(home), "small", loc_small_bundle)
    corrupt = tmp_path / "corrupt.jpg"
    corrupt.write_bytes(b"\xff\xd8\xff not a photo")
    photos = [small_scene / "queries" / "q000_mapping.jpg", small_scene / "queries" / "q003_lighting.jpg",
              small_scene / "queries" / "q017_blank.jpg", corrupt]  # fmt: skip
    env = {**os.environ, "INDOORNAV_HOME": str(home), "INDOORNAV_STORE": "local"}
    cmd = [sys.executable, "-m", "indoornav", "localize", "small", *map(str, photos), "--json",
           "--spot", "--workers", "1"]  # fmt: skip
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    res = out["results"]
    assert [r["image"] for r in res] == [x.name for x in photos]
    assert res[0]["found"] and res[0]["map_version"] == version and set(res[0]) >= ANSWER_KEYS
    assert res[1]["found"]
    assert not res[2]["found"] and "texture" in res[2]["reason"]
    assert not res[3]["found"] and res[3]["error"] and "unreadable" in res[3]["reason"]
    assert "corrupt.jpg: skipped" in p.stderr
    # q000 and q003 were not taken at one spot: the combination says so or keeps one.
    assert "found" in out["combined"]

    missing = subprocess.run(
        [sys.executable, "-m", "indoornav", "localize", "nosuchmap", str(photos[0])],
        env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert missing.returncode == 2 and "no published version" in missing.stderr


@pytest.mark.skipif(not GALLERY.exists(), reason="../shared/datasets/virtual-gallery absent")
def test_virtual_gallery_queries_without_exif(tmp_path):
    from pipeline.localization.kapture import MAPPING_ROOT, mapping_views, query_views
    from pipeline.localization.refmap import build_reference_map

    views = mapping_views(GALLERY)
    model, _, _, params = views[0].intrinsics
    bundle = tmp_path / "vg"
    build_reference_map(
        GALLERY / MAPPING_ROOT,
        bundle,
        image_names=[v.name for v in views],
        camera_model=model,
        camera_params=",".join(map(str, params)),
        known_poses={v.name: v.pose for v in views},
        max_image_size=1024,  # the map need not be fine here: this test is about focal
        max_num_features=4096,
    )
    found = 0
    with Localizer(bundle, "vg", LocalizerConfig(workers=2)) as lz:
        for v in query_views(GALLERY):
            a = lz.localize(v.path.read_bytes(), v.name)
            assert a["diagnostics"]["focal_prior"] == "none"
            if a["found"]:
                found += 1
                est = Pose.from_json(a["cam_from_world"])
                assert np.linalg.norm(est.center - v.pose.center) < 0.1, v.name
                # Focal lengths range 880..1760 px here: each one is estimated.
                assert a["diagnostics"]["focal_px"] == pytest.approx(v.intrinsics[3][0], rel=0.05)
    assert found >= 3


def test_a_killed_worker_does_not_take_the_map_down(loc, queries):
    import signal

    pid = loc.worker_memory()[0][0]
    os.kill(pid, signal.SIGKILL)
    a = loc.localize(queries[0]["bytes"], queries[0]["name"])
    assert a["found"]
    assert pid not in [p for p, _ in loc.worker_memory()]


def _motion_blurred(data: bytes, length: int, theta: float) -> bytes:
    """The photo blurred along a `length`-pixel line at angle `theta` (in linear light),
    saved again as JPEG with its Exif."""
    import io

    import cv2
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        exif = im.info.get("exif", b"")
        lin = (np.asarray(im.convert("RGB"), dtype=np.float32) / 255.0) ** 2.2
    k = np.zeros((length + 2, length + 2), np.float32)
    c, h = (length + 1) / 2, (length - 1) / 2
    d = np.array([np.cos(theta), np.sin(theta)]) * h
    cv2.line(k, tuple(np.round((c - d) * 16).astype(int)), tuple(np.round((c + d) * 16).astype(int)),
             1.0, 1, cv2.LINE_AA, shift=4)  # fmt: skip
    lin = cv2.filter2D(lin, -1, k / k.sum(), borderType=cv2.BORDER_REFLECT)
    out = io.BytesIO()
    Image.fromarray(np.round(255 * lin ** (1 / 2.2)).astype(np.uint8)).save(out, "JPEG", exif=exif)
    return out.getvalue()


def test_motion_blurred_queries_are_placed_right_or_not_at_all(loc_small_bundle, queries):
    """Strong motion blur: the guided second look (docs/localization.md) places photos the
    candidates and direct matching cannot, and neither way gives a wrong answer. Every
    positive query blurred 25 px along 4 directions: on three builds of the map, plain
    placed 15-18 of the 60 and guided 36-37 (18-22 by the guided pass), at most 0.23 m
    off. With 9 photos the gain was 0 or 1 photo, depending on the build: the same photos
    triangulate a little differently from one build to the next, and the test was flaky."""
    from dataclasses import replace

    from pipeline.localization.guided import GuidedOptions

    rng = np.random.default_rng(7)
    blurred = [
        (q, _motion_blurred(q["bytes"], 25, rng.uniform(0, np.pi)))
        for q in queries
        if q["positive"]
        for _ in range(4)
    ]
    # The passes with the map's description of the photo off too: this compares guided
    # matching with the passes before it alone.
    plain_cfg = LocalizerConfig(
        workers=2, guided=GuidedOptions(enabled=False), described_as_map=False
    )
    results = {}
    for label, cfg in (
        ("plain", plain_cfg),
        ("guided", replace(plain_cfg, guided=GuidedOptions())),
    ):
        found, used = 0, 0
        with Localizer(loc_small_bundle, label, cfg) as lz:
            for q, data in blurred:
                a = lz.localize(data, q["name"])
                if not a["found"]:
                    continue
                err = np.linalg.norm(
                    np.array(a["position"]) - Pose.from_json(q["cam_from_world"]).center
                )
                assert err < 0.5, f"{label}: {q['name']} placed {err:.2f} m off"
                found += 1
                used += bool(a["diagnostics"].get("guided"))
        results[label] = (found, used)
    print(len(blurred), results)
    assert results["guided"][0] >= results["plain"][0] + 8
    assert results["guided"][1] >= 8


def test_a_server_fetches_the_live_map_and_the_database_only_for_an_old_index(
    loc_small_bundle, queries, tmp_path
):
    """What only grow reads (mapstore.GROW_ONLY) stays in the store; a version whose
    localisation index is of an older schema gets its database fetched and is re-indexed."""
    import shutil

    from contracts import mapstore
    from contracts.storage import LocalStore
    from pipeline.localization.index import INDEX_SCHEMA
    from services.common import MapVersions
    from services.localize.app import Localizers

    b = tmp_path / "bundle"
    shutil.copytree(loc_small_bundle, b)
    store = LocalStore(tmp_path / "store")
    v1 = mapstore.publish(store, "lib", b)
    versions = MapVersions(store, tmp_path / "cache", poll_s=0.0)
    locs = Localizers()
    q = next(q for q in queries if q["positive"] and q["variant"] == "mapping")
    try:
        loc = locs.get(versions, "lib")
        live = versions.bundle_dir("lib", v1)
        assert not any((live / n).exists() for n in mapstore.GROW_ONLY)
        assert loc.localize(q["bytes"], q["name"])["found"]

        index_json = b / "index" / "index.json"
        meta = json.loads(index_json.read_text())
        index_json.write_text(json.dumps({**meta, "schema": "indoornav-locindex/2"}))
        v2 = mapstore.publish(store, "lib", b)
        loc = locs.get(versions, "lib")
        assert loc.map_version == v2
        old = versions.bundle_dir("lib", v2)
        assert (old / "database.db").is_file()
        assert json.loads((old / "index" / "index.json").read_text())["schema"] == INDEX_SCHEMA
        a = loc.localize(q["bytes"], q["name"])
        assert a["found"] and a["map_version"] == v2
    finally:
        locs.close()


def _dimmed(data: bytes, contrast: float) -> bytes:
    """The photo with its contrast around the mean scaled by `contrast` (a dim room),
    saved again as JPEG with its Exif."""
    import io

    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        exif = im.info.get("exif", b"")
        px = np.asarray(im.convert("RGB"), dtype=np.float32)
    px = np.clip(px.mean() + (px - px.mean()) * contrast, 0, 255)
    out = io.BytesIO()
    Image.fromarray(np.round(px).astype(np.uint8)).save(out, "JPEG", quality=92, exif=exif)
    return out.getvalue()


def test_dim_queries_are_described_as_the_map_photos_were(loc_small_bundle, queries):
    """A dim photo gives SIFT's default few features (8-100 at a fifth of the contrast),
    and the passes fail for want of them; described as the map's photos were (upsampled
    first octave, lower peak threshold; docs/localization.md) it is placed. Every query at
    0.15, 0.2 and 0.25 of its contrast: on three builds of the map 45 of the 45 positives
    placed against 37 without that description, no negative placed either way."""
    dim = [(q, _dimmed(q["bytes"], c)) for q in queries for c in (0.15, 0.2, 0.25)]
    n_pos = sum(q["positive"] for q, _ in dim)
    found = {}
    for as_map in (True, False):
        cfg = LocalizerConfig(workers=2, described_as_map=as_map)
        found[as_map] = 0
        with Localizer(loc_small_bundle, "dim", cfg) as lz:
            for q, data in dim:
                a = lz.localize(data, q["name"])
                if not q["positive"]:
                    assert not a["found"], f"false positive on dimmed {q['name']}"
                    continue
                if a["found"]:
                    err = np.linalg.norm(
                        np.array(a["position"]) - Pose.from_json(q["cam_from_world"]).center
                    )
                    assert err < 0.5, f"{q['name']} placed {err:.2f} m off"
                    found[as_map] += 1
    print(n_pos, found)
    assert found[True] >= n_pos - 2
    assert found[True] >= found[False] + 5
