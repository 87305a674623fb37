"""The retrieval and matching index of one map version, built at map time.

`build_index(bundle_dir)` reads the bundle's model (COLMAP binary in `model/`) and database
(`database.db`, keypoints and descriptors) and writes `index/index.npz` and
`index/index.json` into the bundle. A query never touches the database: the index
holds everything localisation needs, in flat arrays that load in well under a second.

What it holds:
- for every registered map photo, the 3D points its keypoints observe: the candidates' side
  of the 2D-3D matching. The keypoints' own descriptors are not kept (`image_desc`: each
  point's mean descriptor stands for them). They were 64% of the index, 37 of 57 MB for
  300 photos, and the default matching (`LocalizerConfig.matching = "points"`) compares
  the query with the mean descriptors only;
- the 3D points (world frame);
- two global descriptors per photo, for retrieval of the top-k candidate photos by one
  matrix-vector product: a TF-IDF bag of words over a 1024-word vocabulary, and VLAD over
  64 words (both learnt by k-means from a sample of the map's own descriptors);
- one mean descriptor per 3D point, for direct 2D-3D matching without retrieval;
- the map's cameras (for the focal prior of photos from the same phone) and its bounds
  (for the pose sanity check).

VLAD retrieval is the default, chosen by measurement against the bag of words and direct
matching (bench/bench_localization.py, bench/results/localization.json): the bag of words
misses blurred photos, whose fine features fall in other words; direct matching costs
grow with the number of points in the map.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

INDEX_DIR = "index"  # the bundle folder docs/map_bundle.md reserves for it
# 3: without the per-keypoint descriptors, the global descriptors in float16 (a bundle
# with an older index gets a new one when it is first opened: index_folder).
INDEX_SCHEMA = "indoornav-locindex/3"
# Vocabulary size: ~ a few words per photo's feature cloud; 1024 words separate a few
# hundred indoor photos well and assign 4000 query descriptors in a few milliseconds.
DEFAULT_WORDS = 1024
# ~25 samples per word: enough for a stable quantisation, and the build stays in seconds.
VOCAB_SAMPLE = 25000
VLAD_WORDS = 64


class IndexError_(Exception):
    """The bundle cannot be indexed or the index cannot be read."""


@dataclass
class MapIndex:
    """Everything a query needs, in memory. Arrays may be memory-mapped (read-only)."""

    names: list[str]  # per map photo
    image_ids: np.ndarray  # (n,) COLMAP image ids
    offsets: np.ndarray  # (n+1,) into point_idx
    point_idx: np.ndarray  # (N,) int32 into points: the points each photo observes
    points: np.ndarray  # (P, 3) float64, world frame
    point_ids: np.ndarray  # (P,) COLMAP point3D ids
    point_desc: np.ndarray  # (P, 128) uint8, mean descriptor of each track (direct matching)
    vocab: np.ndarray  # (K, 128) float32 centroids of descriptors scaled to ~unit length
    idf: np.ndarray  # (K,) float32
    bow: np.ndarray  # (n, K) float32, L2-normalised TF-IDF
    vlad_words: np.ndarray  # (V, 128) float32, unit rows
    vlad: np.ndarray  # (n, V*128) float32, one unit VLAD vector per photo
    centers: np.ndarray  # (n, 3) camera centres of the map photos
    cameras: list[dict]  # {"model", "width", "height", "params"} per map camera
    image_camera: np.ndarray  # (n,) index into cameras
    meta: dict

    @property
    def num_images(self) -> int:
        return len(self.names)

    def image_slice(self, i: int) -> slice:
        return slice(int(self.offsets[i]), int(self.offsets[i + 1]))

    def image_desc(self, i: int) -> np.ndarray:
        """(m, 128) uint8: a descriptor per point photo `i` observes (the point's mean)."""
        return self.point_desc[self.point_idx[self.image_slice(i)]]


def _find_model_dir(bundle: Path) -> Path:
    for cand in (bundle / "model", bundle / "sparse" / "0", bundle / "sparse", bundle):
        if (cand / "images.bin").exists() or (cand / "images.txt").exists():
            return cand
    raise IndexError_(f"no COLMAP model in {bundle} (looked for model/images.bin)")


def _find_database(bundle: Path) -> Path:
    for cand in (bundle / "database.db", bundle / "model" / "database.db"):
        if cand.exists():
            return cand
    raise IndexError_(f"no COLMAP database in {bundle} (looked for database.db)")


def _words(desc_f: np.ndarray, vocab: np.ndarray, vocab_sq: np.ndarray) -> np.ndarray:
    # argmin ||d - c||^2 = argmax (d.c - |c|^2 / 2); |d| is constant per row.
    return np.argmax(desc_f @ vocab.T - 0.5 * vocab_sq, axis=1)


def kmeans(x: np.ndarray, k: int, rng: np.random.Generator, iters: int = 6) -> np.ndarray:
    """Lloyd's k-means with the assignment as one matrix product (OpenCV's k-means takes
    minutes on a 300-photo map; this takes seconds). Empty clusters are re-seeded. A few
    iterations suffice: retrieval needs a consistent quantisation, not an optimal one."""
    centers = x[rng.choice(len(x), size=k, replace=False)].copy()
    for _ in range(iters):
        w = _words(x, centers, np.sum(centers**2, axis=1))
        order = np.argsort(w, kind="stable")
        ws = w[order]
        starts = np.flatnonzero(np.r_[True, ws[1:] != ws[:-1]])
        used = ws[starts]
        counts = np.diff(np.r_[starts, len(ws)]).astype(np.float32)
        centers[used] = np.add.reduceat(x[order], starts, axis=0) / counts[:, None]
        empty = np.setdiff1d(np.arange(k), used)
        if len(empty):
            centers[empty] = x[rng.choice(len(x), size=len(empty), replace=False)]
    return centers


def vlad_vector(desc_u8: np.ndarray, words: np.ndarray) -> np.ndarray:
    """VLAD of a set of descriptors: residuals to the nearest word summed per word,
    intra-normalised, signed square root, L2. Coarser than the bag of words, and so less
    hurt by blur or lighting, which change which fine words a photo's features fall in."""
    k = len(words)
    if len(desc_u8) == 0:
        return np.zeros(k * 128, np.float32)
    d = desc_u8.astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-12
    assign = np.argmax(d @ words.T, axis=1)
    v = np.zeros((k, 128), np.float32)
    np.add.at(v, assign, d - words[assign])
    v /= np.linalg.norm(v, axis=1, keepdims=True) + 1e-12
    v = v.ravel()
    v = np.sign(v) * np.sqrt(np.abs(v))
    return v / (np.linalg.norm(v) + 1e-12)


def bow_vector(desc_u8: np.ndarray, vocab: np.ndarray, idf: np.ndarray) -> np.ndarray:
    """L2-normalised TF-IDF vector of a set of descriptors."""
    vec = np.zeros(len(vocab), dtype=np.float32)
    if len(desc_u8):
        w = _words(desc_u8.astype(np.float32) / 512.0, vocab, np.sum(vocab**2, axis=1))
        np.add.at(vec, w, 1.0)
        vec *= idf
    n = np.linalg.norm(vec)
    return vec / n if n > 0 else vec


def build_index(
    bundle_dir: str | os.PathLike,
    words: int = DEFAULT_WORDS,
    seed: int = 0,
    image_names: list[str] | None = None,
    out_dir: str | os.PathLike | None = None,
    log=lambda msg: print(msg, file=sys.stderr),
) -> Path:
    """Write the localisation index into `bundle_dir/index/`; returns that folder.

    Idempotent: an existing index newer than the model is kept. `image_names` restricts the
    index to those map photos and `out_dir` writes it elsewhere (the benchmark's maps of
    75 and 150 photos are such subsets of one model)."""
    bundle = Path(bundle_dir)
    out = Path(out_dir) if out_dir else bundle / INDEX_DIR
    model_dir = _find_model_dir(bundle)
    db_path = _find_database(bundle)
    npz = out / "index.npz"
    if (
        npz.exists()
        and npz.stat().st_mtime >= (model_dir / "images.bin").stat().st_mtime
        and _schema(out) == INDEX_SCHEMA
    ):
        return out
    t0 = time.perf_counter()
    rec = pycolmap.Reconstruction(model_dir)
    reg_ids = sorted(rec.reg_image_ids())
    if image_names is not None:
        keep = set(image_names)
        reg_ids = [i for i in reg_ids if rec.image(i).name in keep]
    if not reg_ids:
        raise IndexError_(f"model in {model_dir} has no registered photo")
    if image_names is None:
        p3d_ids = np.array(sorted(rec.point3D_ids()), dtype=np.int64)
    else:
        seen = set()
        for i in reg_ids:
            seen.update(int(p.point3D_id) for p in rec.image(i).points2D if p.has_point3D())
        p3d_ids = np.array(sorted(seen), dtype=np.int64)
    if len(p3d_ids) == 0:
        raise IndexError_(f"model in {model_dir} has no 3D point")
    pid_to_idx = {int(p): i for i, p in enumerate(p3d_ids)}
    points = np.array([rec.point3D(int(p)).xyz for p in p3d_ids], dtype=np.float64)

    cam_keys: dict[int, int] = {}
    cameras: list[dict] = []
    names, image_ids, centers, image_camera = [], [], [], []
    descs, pidx = [], []
    # Sum of descriptors per point for its mean (direct matching's one descriptor per point).
    point_sum = np.zeros((len(p3d_ids), 128), dtype=np.float64)
    point_cnt = np.zeros(len(p3d_ids), dtype=np.int64)
    with pycolmap.Database.open(db_path) as db:
        for iid in reg_ids:
            img = rec.image(iid)
            db_img = db.read_image_with_name(img.name)
            if db_img is None:
                raise IndexError_(f"photo {img.name} of the model is not in the database")
            d = np.asarray(db.read_descriptors(db_img.image_id).data, dtype=np.uint8)
            if d.ndim != 2 or d.shape[1] != 128:
                raise IndexError_(f"unexpected descriptors for {img.name}: {d.shape}")
            sel, ps = [], []
            for k, p2d in enumerate(img.points2D):
                if p2d.has_point3D():
                    sel.append(k)
                    ps.append(pid_to_idx[int(p2d.point3D_id)])
            if len(d) < img.num_points2D():
                raise IndexError_(
                    f"{img.name}: {len(d)} descriptors for {img.num_points2D()} keypoints"
                )
            sel_a = np.array(sel, dtype=np.int64)
            ps_a = np.array(ps, dtype=np.int32)
            dd = d[sel_a] if len(sel_a) else np.zeros((0, 128), np.uint8)
            descs.append(dd)
            pidx.append(ps_a)
            np.add.at(point_sum, ps_a, dd.astype(np.float64))
            np.add.at(point_cnt, ps_a, 1)
            cam = img.camera
            if img.camera_id not in cam_keys:
                cam_keys[img.camera_id] = len(cameras)
                cameras.append(
                    {
                        "model": cam.model.name,
                        "width": int(cam.width),
                        "height": int(cam.height),
                        "params": [float(v) for v in cam.params],
                    }
                )
            names.append(img.name)
            image_ids.append(iid)
            centers.append(img.projection_center())
            image_camera.append(cam_keys[img.camera_id])

    offsets = np.zeros(len(descs) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(d) for d in descs])
    desc = np.concatenate(descs) if offsets[-1] else np.zeros((0, 128), np.uint8)
    point_idx = np.concatenate(pidx).astype(np.int32)
    point_desc = np.clip(np.rint(point_sum / np.maximum(point_cnt, 1)[:, None]), 0, 255).astype(
        np.uint8
    )

    # Vocabulary: k-means over a sample of descriptors (fixed seed: a rebuild is identical).
    rng = np.random.default_rng(seed)
    k = int(min(words, max(8, len(desc) // 20)))
    sample_idx = rng.choice(len(desc), size=min(VOCAB_SAMPLE, len(desc)), replace=False)
    sample = desc[sample_idx].astype(np.float32) / 512.0
    vocab = kmeans(sample, k, rng)
    vocab = vocab.astype(np.float32)
    vocab_sq = np.sum(vocab**2, axis=1)
    tf = np.zeros((len(names), k), dtype=np.float32)
    for i in range(len(names)):
        w = _words(desc[offsets[i] : offsets[i + 1]].astype(np.float32) / 512.0, vocab, vocab_sq)
        np.add.at(tf[i], w, 1.0)
    df = np.count_nonzero(tf > 0, axis=0)
    idf = np.log((len(names) + 1) / (df + 1)).astype(np.float32) + 1e-3
    bow = tf * idf
    bow /= np.maximum(np.linalg.norm(bow, axis=1, keepdims=True), 1e-12)

    vsample = sample / (np.linalg.norm(sample, axis=1, keepdims=True) + 1e-12)
    vwords = kmeans(vsample, min(VLAD_WORDS, k), rng)
    vwords /= np.linalg.norm(vwords, axis=1, keepdims=True) + 1e-12
    vlad = np.stack(
        [vlad_vector(desc[offsets[i] : offsets[i + 1]], vwords) for i in range(len(names))]
    )

    centers_a = np.array(centers, dtype=np.float64)
    # Robust extent: a few stray points far outside the room must not widen it.
    lo, hi = np.percentile(points, 0.5, axis=0), np.percentile(points, 99.5, axis=0)
    meta = {
        "schema": INDEX_SCHEMA,
        "names": names,
        "cameras": cameras,
        "words": k,
        "num_images": len(names),
        "num_points3D": len(p3d_ids),
        "num_descriptors": int(len(desc)),
        "bounds": {
            "points_lo": lo.tolist(),
            "points_hi": hi.tolist(),
            "centers_lo": centers_a.min(axis=0).tolist(),
            "centers_hi": centers_a.max(axis=0).tolist(),
        },
        "build_s": None,
    }
    out.mkdir(parents=True, exist_ok=True)
    # Written to temporary names and renamed: a reader never sees half an index.
    fd, tmp_npz = tempfile.mkstemp(dir=out, prefix=".index.", suffix=".npz")
    os.close(fd)
    np.savez(
        tmp_npz,
        image_ids=np.array(image_ids, dtype=np.int64),
        offsets=offsets,
        point_idx=point_idx,
        points=points,
        point_ids=p3d_ids,
        point_desc=point_desc,
        vocab=vocab,
        idf=idf,
        # float16 on disk: unit vectors whose dot products only rank photos
        bow=bow.astype(np.float16),
        vlad_words=vwords.astype(np.float32),
        vlad=vlad.astype(np.float16),
        centers=centers_a,
        image_camera=np.array(image_camera, dtype=np.int32),
    )
    meta["build_s"] = round(time.perf_counter() - t0, 3)
    tmp_json = out / ".index.json.tmp"
    tmp_json.write_text(json.dumps(meta))
    os.replace(tmp_json, out / "index.json")
    os.replace(tmp_npz, npz)
    log(
        f"localization index: {len(names)} photos, {len(p3d_ids)} points, "
        f"{len(desc)} descriptors, {k} words in {meta['build_s']} s"
    )
    return out


def _schema(folder: Path) -> str | None:
    try:
        return json.loads((folder / "index.json").read_text()).get("schema")
    except (OSError, ValueError):
        return None


def index_is_current(bundle_dir: str | os.PathLike) -> bool:
    """Whether the bundle has an index of this schema (else `index_folder` builds one,
    from the bundle's model and database)."""
    folder = Path(bundle_dir) / INDEX_DIR
    return (folder / "index.npz").exists() and _schema(folder) == INDEX_SCHEMA


def index_folder(bundle_dir: str | os.PathLike) -> Path:
    """The index folder of a bundle, built first if the bundle has none or has one of an
    older schema (a bundle published before this version of the index)."""
    if not index_is_current(bundle_dir):
        build_index(bundle_dir)
    return Path(bundle_dir) / INDEX_DIR


def load_index(bundle_dir: str | os.PathLike) -> MapIndex:
    """Load the index of a bundle (building it first if the bundle has none)."""
    folder = index_folder(bundle_dir)
    try:
        meta = json.loads((folder / "index.json").read_text())
    except (OSError, ValueError) as exc:
        raise IndexError_(f"unreadable index in {folder}: {exc}") from exc
    if meta.get("schema") != INDEX_SCHEMA:
        raise IndexError_(
            f"index in {folder} has schema {meta.get('schema')!r}, want {INDEX_SCHEMA}"
        )
    # np.load memory-maps only plain .npy; an uncompressed .npz is read in one go, which
    # at ~100 MB for a 300-photo map is fast enough and happens once per worker.
    z = np.load(folder / "index.npz")
    return MapIndex(
        names=list(meta["names"]),
        image_ids=z["image_ids"],
        offsets=z["offsets"],
        point_idx=z["point_idx"],
        points=z["points"],
        point_ids=z["point_ids"],
        point_desc=z["point_desc"],
        vocab=z["vocab"],
        idf=z["idf"],
        bow=z["bow"].astype(np.float32),
        vlad_words=z["vlad_words"],
        vlad=z["vlad"].astype(np.float32),
        centers=z["centers"],
        cameras=list(meta["cameras"]),
        image_camera=z["image_camera"],
        meta=meta,
    )
