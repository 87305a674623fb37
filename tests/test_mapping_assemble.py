"""The bundle-assembly step (pipeline/mapping/assemble.py) on a tiny real input: a COLMAP
database with three photos, a two-photo pycolmap model, a retrieval index; checked file by
file against docs/map_bundle.md, without running the mapper (fast)."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass

import numpy as np
import pytest

from pipeline import mapbundle
from pipeline.mapping import database as dbm
from pipeline.mapping.assemble import BundleContents, Timer, write_bundle
from pipeline.mapping.build import BuildOptions, BuildSummary, workspace
from pipeline.mapping.features import ExifCamera, ImageFeatures, PhotoFailure
from pipeline.mapping.georef import GeorefResult, Similarity
from pipeline.mapping.retrieval import RetrievalIndex

W, H = 320, 240
POINTS = np.array([[0.0, 0.0, 5.0], [1.0, 0.5, 6.0], [-1.0, -0.5, 4.0]])
SUMMARY_KEYS = {
    "bundle_dir", "photos_given", "photos_registered", "points", "fragments",
    "mean_reprojection_error_px", "metric", "failures", "timings_s", "pairs_matched",
    "pairs_verified", "warnings", "cpu_s", "registered_new", "registered_ratio",
}  # fmt: skip


@dataclass
class _Part:
    """A caller's part of report.json (build.BuildReport, grow.GrowReport)."""

    photos_new: int

    def to_json(self) -> dict:
        return {"photos_new": self.photos_new, "merge": None}


def _model(focal: float):
    """Photos a.jpg and b.jpg registered (camera 1, refined to `focal`), three points."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId.SIMPLE_RADIAL, focal, W, H)
    rec.add_camera_with_trivial_rig(cam)
    for k, name in enumerate(["a.jpg", "b.jpg"]):
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.eye(3)), np.array([-0.5 * k, 0, 0]))
        im = pycolmap.Image(name=name, camera_id=1, image_id=k + 1)
        uv = [np.asarray(cam.img_from_cam(pose * x)) for x in POINTS]
        im.points2D = pycolmap.Point2DList([pycolmap.Point2D(p) for p in uv])
        rec.add_image_with_trivial_frame(im, pose)
    for p, x in enumerate(POINTS):
        track = pycolmap.Track()
        track.add_element(1, p)
        track.add_element(2, p)
        rec.add_point3D(x, track)
    return rec


def _contents(ws, tmp_path, **over) -> BundleContents:
    """Photos a, b, c (one camera) in the database; a and b in the model; d failed."""
    rng = np.random.default_rng(0)
    names = ["a.jpg", "b.jpg", "c.jpg"]
    feats = [
        ImageFeatures(n, "", ExifCamera(W, H, "Acme", "One"), kp, desc)
        for n, kp, desc in zip(
            names,
            rng.uniform(0, W, (3, 40, 4)).astype(np.float32),
            rng.integers(0, 255, (3, 40, 128)).astype(np.uint8),
            strict=True,
        )
    ]
    ws.open_database()
    _, groups = dbm.add_images(ws.db, feats)
    index = RetrievalIndex.learn([f.descriptors for f in feats])
    index.add(names, [f.descriptors for f in feats])
    gcp = tmp_path / "gcp.csv"
    gcp.write_text("image,x,y,z\na.jpg,0,1.5,0\nb.jpg,1,1.5,0\nc.jpg,2,1.5,0\n")
    timer = Timer(None)
    with timer.stage("features"):
        pass
    georef = GeorefResult(True, "gcp", Similarity(2.0, np.eye(3), np.zeros(3)), ["a.jpg"])
    fields = dict(
        kind="build",
        models=[_model(410.0)],
        georef=georef,
        camera_groups=groups,
        photos=["a.jpg", "b.jpg", "c.jpg", "d.jpg"],
        failed={"d.jpg"},
        failures=[PhotoFailure("d.jpg", "corrupt: not a JPEG")],
        retrieval=index,
        pairs_matched=3,
        pairs_verified=2,
        report=_Part(photos_new=4),
        gcp=gcp,
        options=BuildOptions(localization_index=False),
        warnings=["one warning"],
        timer=timer,
    )
    return BundleContents(**{**fields, **over})


def test_write_bundle_writes_every_file_of_the_format(tmp_path):
    out = tmp_path / "maps" / "v1"
    with workspace(out, "test-assemble-") as ws:
        summary = write_bundle(_contents(ws, tmp_path), ws)
        assert ws.db is None  # closed before the rename
    assert isinstance(summary, BuildSummary)
    assert [p.name for p in out.parent.iterdir()] == ["v1"]  # the temporary name is gone
    b = mapbundle.load(out)
    assert b.manifest["schema"] == mapbundle.SCHEMA and b.manifest["kind"] == "build"
    files = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    assert b.manifest["files"] == [f for f in files if f != mapbundle.MANIFEST]
    assert {"database.db", "cameras.json", "photos.json", "failures.json", "stats.json",
            "report.json", "retrieval.npz", "gcp.csv", "model/images.bin"} <= set(files)  # fmt: skip
    assert b.reconstruction().num_reg_images() == 2
    assert b.photos == [
        {"name": "a.jpg", "state": "registered"},
        {"name": "b.jpg", "state": "registered"},
        {"name": "c.jpg", "state": "unregistered"},
        {"name": "d.jpg", "state": "failed"},
    ]
    assert b.failures == [
        {"name": "d.jpg", "reason": "corrupt: not a JPEG"},
        {"name": "c.jpg", "reason": "unregistered: no model could place it"},
    ]
    (cam,) = b.cameras  # the refined intrinsics, and the EXIF group they stand for
    assert cam["camera_id"] == 1 and cam["model"] == "SIMPLE_RADIAL"
    assert cam["params"][0] == pytest.approx(410.0)
    assert cam["group"] == {
        "width": W, "height": H, "make": "Acme", "model": "One", "focal_length_35mm": None,
    }  # fmt: skip
    assert b.retrieval().names == ["a.jpg", "b.jpg", "c.jpg"]  # all but the failed (and retired)
    assert b.gcp_path.read_text().startswith("image,x,y,z\na.jpg")
    assert b.stats == {
        "photos_given": 4, "photos_registered": 2, "points": 3,
        "mean_reprojection_error_px": pytest.approx(0.0, abs=1e-6),
        "mean_track_length": 2.0, "mean_observations_per_photo": 3.0,
        "registered_ratio": 0.5, "fragments": 1, "metric": True, "failed": 2,
    }  # fmt: skip
    r = b.report
    assert list(r) == ["photos_new", "merge", "kind", "timings_s", "cpu_s", "georeferencing",
                       "pairs_matched", "pairs_verified", "options", "warnings"]  # fmt: skip
    assert r["kind"] == "build" and r["photos_new"] == 4 and r["merge"] is None
    assert list(r["timings_s"]) == ["features", "bundle", "total"]
    assert r["georeferencing"]["method"] == "gcp" and r["georeferencing"]["gcp_used"] == ["a.jpg"]
    assert r["options"]["localization_index"] is False
    assert r["options"]["features"] == json.loads(json.dumps(r["options"]["features"]))
    assert (r["pairs_matched"], r["pairs_verified"], r["warnings"]) == (3, 2, ["one warning"])
    s = summary.to_json()
    assert set(s) == SUMMARY_KEYS
    assert s["bundle_dir"] == str(out) and s["failures"] == b.failures
    assert (s["photos_given"], s["photos_registered"], s["points"], s["fragments"]) == (4, 2, 3, 1)
    assert s["registered_ratio"] == 0.5 and s["metric"] is True
    assert s["timings_s"] == r["timings_s"] and s["cpu_s"] == r["cpu_s"]
    assert s["registered_new"] is None


def test_write_bundle_notes_a_missing_localisation_index(tmp_path, monkeypatch):
    import pipeline.localization

    # The import fails: no module, and none on the package either (an earlier test may
    # have imported it, which sets the attribute `from ... import index` would find).
    monkeypatch.setitem(sys.modules, "pipeline.localization.index", None)
    monkeypatch.delattr(pipeline.localization, "index", raising=False)
    out = tmp_path / "v1"
    with workspace(out, "test-assemble-") as ws:
        c = _contents(ws, tmp_path, kind="grow", gcp=None, options=BuildOptions())
        summary = write_bundle(c, ws)
    b = mapbundle.load(out)
    assert b.manifest["kind"] == "grow" and b.report["kind"] == "grow"
    assert b.gcp_path is None and "gcp.csv" not in b.manifest["files"]
    assert "localization_index" in b.report["timings_s"]
    assert summary.warnings[-1].startswith("pipeline.localization.index not available")
    assert b.report["warnings"] == summary.warnings


def test_a_failed_assembly_leaves_nothing(tmp_path):
    out = tmp_path / "v1"
    with pytest.raises(FileNotFoundError), workspace(out, "test-assemble-") as ws:
        write_bundle(_contents(ws, tmp_path, gcp=tmp_path / "missing.csv"), ws)
    assert list(tmp_path.glob("*v1*")) == [] and ws.db is None
    assert not ws.work.exists()
