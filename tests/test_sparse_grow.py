"""Sparse uploads pull together (issue 18): every second photo of the small scene's walk
built alone (thin: it may fall apart, and must say so), then grown with the photos in
between: one metric model of the whole walk. Real pycolmap on rendered photos."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from pipeline import mapbundle
from pipeline.mapping.georef import camera_centres

pytestmark = pytest.mark.slow


def test_every_second_photo_then_the_rest(ray_running, small_scene, tmp_path):
    from pipeline.mapping import build_map, grow_map

    photos = sorted((small_scene / "images").iterdir())
    dirs = {}
    for name, part in (("sparse", photos[::2]), ("between", photos[1::2])):
        dirs[name] = tmp_path / name
        dirs[name].mkdir()
        for p in part:
            os.symlink(p.resolve(), dirs[name] / p.name)
    sparse = build_map(dirs["sparse"], tmp_path / "a", gcp=small_scene / "ground_truth" / "gcp.csv")
    # The sparse set alone: whatever it gives, it says so.
    b = mapbundle.load(sparse.bundle_dir)
    states = {p["name"]: p["state"] for p in b.photos}
    assert len(states) == len(photos[::2])
    assert sum(s == "registered" for s in states.values()) == sparse.photos_registered
    assert sparse.fragments == 1 + len(b.report["other_fragments"])
    unplaced = {f["name"] for f in sparse.failures if f["reason"].startswith("unregistered")}
    assert unplaced == {n for n, s in states.items() if s == "unregistered"}
    # GCPs name photos of the whole walk: those of the sparse set it could not place, and
    # the odd ones, are reported, not fatal.
    grown = grow_map(sparse.bundle_dir, dirs["between"], tmp_path / "b")
    assert grown.photos_registered >= len(photos) - 1, (sparse.photos_registered, grown)
    assert grown.fragments == 1 and grown.metric
    truth = {d["name"]: np.array(d["position"])
             for d in json.loads((small_scene / "ground_truth" / "images.json").read_text())}  # fmt: skip
    got = camera_centres(mapbundle.load(grown.bundle_dir).reconstruction())
    err = [np.linalg.norm(got[n] - truth[n]) for n in got]
    assert np.median(err) < 0.03, np.median(err)
