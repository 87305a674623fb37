"""Worker processes that hold one map version's index in memory.

Each worker loads the index once (in the pool's initializer) and keeps a SIFT extractor;
a query sends it the photo's bytes (extraction and retrieval) and then the query's
descriptors with a share of the candidate photos (matching). Processes, not threads:
SIFT and the Python parts of matching hold the GIL, and two cores should serve two
queries at once. `spawn`, not `fork`: the parent may run threads (a web server, Ray).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from pipeline.localization.guided import guided_matches, project
from pipeline.localization.index import MapIndex, load_index
from pipeline.localization.matching import (
    Matches,
    MatchOptions,
    TopTwo,
    candidate_points,
    match_images,
    match_points,
    retrieve,
    top_two,
)
from pipeline.localization.query import BadImage, FeatureExtractor, QueryFeatures

_STATE: dict = {}


@dataclass
class Extracted:
    features: QueryFeatures
    candidates: list[tuple[int, float]]
    timings_ms: dict
    pid: int


def _init(bundle_dir: str, sift: dict) -> None:
    # One thread per worker: the pool is the parallelism, and oversubscribing two cores
    # with BLAS threads only adds latency.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    index = load_index(bundle_dir)
    ext = FeatureExtractor(**sift)
    _STATE.update(index=index, extractor=ext)
    # Warm up: the extractor's first call allocates its pyramid buffers.
    rng = np.random.default_rng(0)
    ext._extractor().extract_from_uint8_array((rng.random((256, 256)) * 255).astype(np.uint8))


def _index() -> MapIndex:
    return _STATE["index"]


def w_ping() -> tuple[int, int]:
    """(pid, resident set size in bytes) of a worker."""
    rss = 0
    try:
        with open("/proc/self/statm") as f:
            rss = int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:
        pass
    return os.getpid(), rss


def _map_extractor() -> FeatureExtractor:
    """SIFT as the mapping described the map's photos (pipeline.mapping.features): the
    upsampled first octave and the lower peak threshold, made on first use."""
    ext = _STATE.get("map_extractor")
    if ext is None:
        from pipeline.mapping.features import FeatureOptions

        base = _STATE["extractor"]
        ext = FeatureExtractor(base.max_side, base.max_features, first_octave=-1,
                               peak_threshold=FeatureOptions().peak_threshold)  # fmt: skip
        _STATE["map_extractor"] = ext
    return ext


def w_extract_safe(
    image_bytes: bytes, top_k: int, method: str, as_map: bool = False
) -> Extracted | BadImage:
    """Decode, SIFT and retrieval (`as_map`: SIFT with the mapping's settings). A bad
    photo is returned, not raised: it is an answer, not a worker failure."""
    try:
        feats = (_map_extractor() if as_map else _STATE["extractor"])(image_bytes)
    except BadImage as exc:
        return exc
    t0 = time.perf_counter()
    cands = retrieve(_index(), feats.descriptors, top_k, method) if len(feats.descriptors) else []
    timings = dict(feats.timings_ms)
    timings["retrieval"] = (time.perf_counter() - t0) * 1e3
    return Extracted(feats, cands, timings, os.getpid())


def w_match(desc_u8: np.ndarray, images: list[int], opts: MatchOptions) -> tuple[Matches, float]:
    t0 = time.perf_counter()
    m = match_images(_index(), desc_u8, images, opts)
    return m, (time.perf_counter() - t0) * 1e3


def w_match_union(
    desc_u8: np.ndarray, images: list[int] | None, part: int, parts: int
) -> tuple[TopTwo, float]:
    """This worker's share (every `parts`-th point) of the candidates' points; every
    point of the map when `images` is None (direct matching)."""
    t0 = time.perf_counter()
    if images is None:
        pts = np.arange(len(_index().points), dtype=np.int64)[part::parts]
    else:
        pts = candidate_points(_index(), images)[part::parts]
    tt = top_two(_index(), desc_u8, pts)
    return tt, (time.perf_counter() - t0) * 1e3


def w_match_guided(
    keypoints: np.ndarray,
    desc_u8: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    camera,
    radius_px: float,
    opts: MatchOptions,
) -> tuple[Matches, float]:
    """Guided matching (pipeline.localization.guided) at the pose (R, t) of `camera` (a
    pycolmap.Camera of the query's size) against every map point it sees."""
    t0 = time.perf_counter()
    index = _index()
    ids, uv = project(index.points, R, t, camera.img_from_cam, camera.width, camera.height)
    m = guided_matches(keypoints, desc_u8, ids, uv, index.point_desc[ids], radius_px, opts)
    return m, (time.perf_counter() - t0) * 1e3


def w_match_direct(desc_u8: np.ndarray, opts: MatchOptions) -> tuple[Matches, float]:
    t0 = time.perf_counter()
    m = match_points(_index(), desc_u8, opts)
    return m, (time.perf_counter() - t0) * 1e3


class MatcherPool:
    """A process pool whose workers all hold the same map version."""

    def __init__(self, bundle_dir: str, workers: int, sift: dict):
        self.workers = workers
        self._ex = ProcessPoolExecutor(
            max_workers=workers,
            mp_context=mp.get_context("spawn"),
            initializer=_init,
            initargs=(str(bundle_dir), sift),
        )
        # Start every worker now (and fail now if the index cannot be loaded), so that the
        # first query does not pay for process start and index load. Each ping holds its
        # worker for a moment, which makes the pool start all of them.
        futs = [self._ex.submit(_hold_then_ping, 0.2) for _ in range(workers)]
        self.worker_info = [f.result() for f in futs]

    def submit(self, fn, *args) -> Future:
        return self._ex.submit(fn, *args)

    def memory(self) -> list[tuple[int, int]]:
        futs = [self._ex.submit(_hold_then_ping, 0.2) for _ in range(self.workers)]
        return sorted({f.result() for f in futs})

    def shutdown(self) -> None:
        self._ex.shutdown(wait=True, cancel_futures=False)


def _hold_then_ping(hold_s: float) -> tuple[int, int]:
    time.sleep(hold_s)
    return w_ping()
