"""The Localizer: one loaded map version, many concurrent queries, hot swap.

    loc = Localizer("data/.../versions/0003", map_version="0003")
    answer = loc.localize(jpeg_bytes, name="me.jpg")
    loc.swap("data/.../versions/0004", map_version="0004")  # in-flight queries finish on 0003
    loc.close()

A query: the photo's bytes go to a pool worker (decode, EXIF focal prior, resize, SIFT,
retrieval of the top-k map photos); the candidates are split over the workers for matching;
the merged 2D-3D correspondences go to pycolmap's absolute pose (LO-RANSAC + refinement) in
the calling thread; the pose is accepted by inlier count and ratio and by sanity (inside the
map's bounds, at a plausible height). Nothing is written to disk.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.geometry import level_of
from pipeline.localization.guided import GuidedOptions, decoys
from pipeline.localization.index import index_folder
from pipeline.localization.matching import Matches, MatchOptions, merge, merge_top_two
from pipeline.localization.pool import (
    Extracted,
    MatcherPool,
    w_extract_safe,
    w_match,
    w_match_guided,
    w_match_union,
)
from pipeline.localization.pose import (
    CameraHypothesis,
    PoseOptions,
    PoseResult,
    best_pose,
    camera_hypotheses,
    centre_sigma_m,
    estimate_pose,
    sanity_reason,
)
from pipeline.localization.query import DEFAULT_MAX_FEATURES, DEFAULT_MAX_SIDE, BadImage
from pipeline.navigation.levels import detect_levels

MIN_QUERY_FEATURES = 50


@dataclass(frozen=True)
class LocalizerConfig:
    top_k: int = 8
    # Candidates: top-k photos by "vocab" (bag of words), "vlad" or "both"; or "direct":
    # match against every 3D point, no candidates.
    retrieval: str = "vlad"
    # "points": the query against the candidates' 3D points, each once (its mean
    # descriptor), split over the workers; "images": against each candidate photo's
    # points (the same mean descriptors: the index keeps no per-keypoint ones), photos
    # split over the workers (neighbouring photos share most points, so this compares the
    # same points several times).
    matching: str = "points"
    # When the candidates give no pose, match once more against every 3D point.
    fallback_direct: bool = True
    # When no pass got near a pose for want of features or matches: the passes once
    # more with the photo described as the map's photos were (pipeline.mapping.features).
    described_as_map: bool = True
    max_side: int = DEFAULT_MAX_SIDE
    max_features: int = DEFAULT_MAX_FEATURES
    first_octave: int = 0
    peak_threshold: float | None = None
    workers: int = 0  # 0: one per core
    match: MatchOptions = field(default_factory=MatchOptions)
    pose: PoseOptions = field(default_factory=PoseOptions)
    # When both passes fail for want of matches: matching guided by their tentative pose.
    guided: GuidedOptions = field(default_factory=GuidedOptions)


def _version_of(bundle: Path) -> str:
    """The bundle manifest's version id (set when published), else the folder's name."""
    try:
        v = json.loads((bundle / "manifest.json").read_text()).get("version")
    except (OSError, ValueError):
        v = None
    return str(v) if v else bundle.name


def _metric(bundle_dir: Path) -> bool:
    """Whether the map is in metres (its GCPs agree with it: stats.json)."""
    try:
        return bool(json.loads((Path(bundle_dir) / "stats.json").read_text()).get("metric"))
    except (OSError, ValueError):
        return False


class _MapState:
    """One map version: its pool and what the calling side needs (points, bounds)."""

    def __init__(self, bundle_dir: Path, map_version: str, config: LocalizerConfig):
        self.bundle_dir = bundle_dir
        self.map_version = map_version
        folder = index_folder(bundle_dir)
        meta = json.loads((folder / "index.json").read_text())
        with np.load(folder / "index.npz") as z:
            self.points = np.array(z["points"])
            centres = np.array(z["centers"])
        self.cameras: list[dict] = meta["cameras"]
        self.bounds: dict = meta["bounds"]
        self.names: list[str] = meta["names"]
        # The floor heights of the map's levels, lowest first, found from its cameras as
        # the navigation finds them (pipeline/navigation/levels.py): a map of one storey
        # has one, and answers level 0; so does a map without scale (heights in no unit).
        self.floors: list[float] = [0.0]
        if _metric(bundle_dir):
            order = np.argsort(np.array(self.names), kind="stable")
            levels = detect_levels(centres, order)
            if len(levels) > 1:
                self.floors = [lv.floor_y for lv in levels.anchored()]
        self.meta = meta
        workers = config.workers or os.cpu_count() or 1
        self._workers = workers
        self._pool_lock = threading.Lock()
        sift = {
            "max_side": config.max_side,
            "max_features": config.max_features,
            "first_octave": config.first_octave,
            "peak_threshold": config.peak_threshold,
        }
        self._sift = sift
        self.pool = MatcherPool(str(bundle_dir), workers, sift)
        self._active = 0
        self._cv = threading.Condition()

    def replace_broken_pool(self, broken: MatcherPool) -> None:
        """A worker died (killed, out of memory): start a new pool, once per breakage."""
        with self._pool_lock:
            if self.pool is broken:
                broken.shutdown()
                self.pool = MatcherPool(str(self.bundle_dir), self._workers, self._sift)

    def acquire(self) -> None:
        with self._cv:
            self._active += 1

    def release(self) -> None:
        with self._cv:
            self._active -= 1
            self._cv.notify_all()

    def drain_and_close(self, timeout: float | None = None) -> None:
        with self._cv:
            self._cv.wait_for(lambda: self._active == 0, timeout)
        self.pool.shutdown()

    def retire(self) -> None:
        """Shut the pool down, in the background, once the queries still running on it
        are done."""
        threading.Thread(target=self.drain_and_close, name="retire-map", daemon=True).start()


class Localizer:
    """Localises photos against one map version; thread-safe."""

    def __init__(
        self,
        bundle_dir: str | os.PathLike,
        map_version: str | None = None,
        config: LocalizerConfig | None = None,
    ):
        self.config = config or LocalizerConfig()
        bundle = Path(bundle_dir)
        self._lock = threading.Lock()
        self._state = _MapState(bundle, map_version or _version_of(bundle), self.config)

    @property
    def map_version(self) -> str:
        return self._state.map_version

    def swap(self, bundle_dir: str | os.PathLike, map_version: str | None = None) -> None:
        """Load another map version and route new queries to it; queries already running
        finish on the old one, whose workers are then stopped. Loading happens before the
        switch, so no query waits for it."""
        bundle = Path(bundle_dir)
        new = _MapState(bundle, map_version or _version_of(bundle), self.config)
        with self._lock:
            old, self._state = self._state, new
        old.retire()

    def close(self, timeout: float = 60.0) -> None:
        """Stop the workers, after the queries in flight (waits up to `timeout` s)."""
        with self._lock:
            st = self._state
        st.drain_and_close(timeout)

    def __enter__(self) -> Localizer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def worker_memory(self) -> list[tuple[int, int]]:
        """[(pid, resident bytes)] of the current map version's workers."""
        return self._state.pool.memory()

    def localize(self, image_bytes: bytes, name: str | None = None) -> dict:
        """DESIGN.md's /localize answer plus `stages_ms` and `diagnostics`.

        Raises BadImage (a ValueError) when the bytes are not a readable photo."""
        with self._lock:
            st = self._state
            st.acquire()
        try:
            pool = st.pool
            try:
                return self._localize(st, pool, image_bytes, name)
            except BrokenProcessPool:
                # One retry on a fresh pool: a dead worker must not take the map down.
                st.replace_broken_pool(pool)
                return self._localize(st, st.pool, image_bytes, name)
        finally:
            st.release()

    def _match_all(self, pool: MatcherPool, desc: np.ndarray) -> tuple[Matches, float]:
        """Direct matching against every 3D point of the map, split over the workers."""
        n = pool.workers
        futs = [pool.submit(w_match_union, desc, None, j, n) for j in range(n)]
        tops = [f.result() for f in futs]
        return merge_top_two([t for t, _ in tops], self.config.match), max(ms for _, ms in tops)

    def _localize(
        self, st: _MapState, pool: MatcherPool, image_bytes: bytes, name: str | None
    ) -> dict:
        t0 = time.perf_counter()
        cfg = self.config
        stages: dict[str, float] = {}
        diag: dict = {"image": name} if name else {}

        def answer(found: bool, **kw) -> dict:
            stages["total"] = (time.perf_counter() - t0) * 1e3
            out = {"found": found, **kw, "map_version": st.map_version}
            if found:
                out["level"] = level_of(kw["position"][1], st.floors)
            out["elapsed_ms"] = round(stages["total"], 1)
            out["stages_ms"] = {k: round(v, 1) for k, v in stages.items()}
            out["diagnostics"] = diag
            return out

        method = cfg.retrieval if cfg.retrieval != "direct" else "vocab"
        ex = pool.submit(w_extract_safe, image_bytes, cfg.top_k, method).result()
        if isinstance(ex, BadImage):
            raise ex
        t_ex = time.perf_counter()
        stages.update(ex.timings_ms)
        stages["queue_ipc"] = (t_ex - t0) * 1e3 - sum(ex.timings_ms.values())
        feats = ex.features
        diag["features"] = len(feats.descriptors)
        diag["focal_prior"] = feats.prior.source
        n0 = len(feats.descriptors)
        if n0 < MIN_QUERY_FEATURES:
            found, kw = False, {"reason": f"too little texture ({n0} features)", "_retry": True}
        else:
            found, kw = self._passes(st, pool, ex, stages, diag, "")
        if not found and cfg.described_as_map and kw.get("_retry"):
            # No pass got near a pose for want of features or matches: describe the photo
            # as the map's photos were (an upsampled first octave, a lower peak threshold),
            # which finds more features in a plain or dim view, and try the passes again.
            fx = pool.submit(w_extract_safe, image_bytes, cfg.top_k, method, True).result()
            n1 = 0 if isinstance(fx, BadImage) else len(fx.features.descriptors)
            if n1 > n0 and n1 >= MIN_QUERY_FEATURES:
                diag["as_map_first"] = kw.get("reason")
                diag["as_map_features"] = n1
                stages.update({"as_map_" + k: v for k, v in fx.timings_ms.items()})
                found, kw = self._passes(st, pool, fx, stages, diag, "as_map_")
        kw.pop("_retry", None)
        return answer(found, **kw)

    def _passes(
        self,
        st: _MapState,
        pool: MatcherPool,
        ex: Extracted,
        stages: dict,
        diag: dict,
        prefix: str,
    ) -> tuple[bool, dict]:
        """The candidates' points, then every point, then matching guided by a tentative
        pose: (found, answer fields)."""
        cfg = self.config
        direct = cfg.retrieval == "direct"
        found, kw = self._match_and_pose(st, pool, ex, direct, stages, diag, prefix)
        tried = [kw.pop("_matches", None)]
        if not found and not direct and cfg.fallback_direct and kw.get("_retry"):
            # The candidates did not hold the photo's place (blur and novel views defeat
            # global descriptors more than local matching): match against every point.
            diag[prefix + "first_pass"] = kw.get("reason")
            found, kw = self._match_and_pose(st, pool, ex, True, stages, diag, prefix + "fallback_")
            tried.append(kw.pop("_matches", None))
        if not found and cfg.guided.enabled and kw.get("_retry"):
            ok, gkw = self._guided(st, pool, ex, [m for m in tried if m is not None], stages, diag)
            if ok or "inliers" in gkw:  # the guided pass got as far as a pose: its answer
                found, kw = ok, gkw
        return found, kw

    def _guided(
        self,
        st: _MapState,
        pool: MatcherPool,
        ex: Extracted,
        tried: list[Matches],
        stages: dict,
        diag: dict,
    ) -> tuple[bool, dict]:
        """The guided second look (pipeline.localization.guided): a tentative pose from
        the passes' matches together, matching guided by it and by two decoys (the chance
        level), the pose again from the guided matches, accepted on the usual terms and
        above chance."""
        cfg, g = self.config, self.config.guided
        feats = ex.features
        t0 = time.perf_counter()
        m = merge(tried)
        p2d, p3d = feats.keypoints[m.query_idx], st.points[m.point_idx]
        hyps = camera_hypotheses(feats.prior, feats.width, feats.height, st.cameras)
        tent, _ = best_pose(p2d, p3d, hyps, cfg.pose, feats.scale, feats.width, feats.height)
        if tent is None:
            stages["guided"] = (time.perf_counter() - t0) * 1e3
            return False, {"reason": "no tentative pose"}
        diag["guided_tentative"] = {"inliers": tent.inliers, "ratio": round(tent.inlier_ratio, 3)}
        if tent.inliers < g.min_tentative_inliers or tent.inlier_ratio < cfg.pose.min_inlier_ratio:
            stages["guided"] = (time.perf_counter() - t0) * 1e3
            return False, {"reason": "tentative pose too weak"}
        radius = g.radius_px * max(feats.scale, 1.0)
        yaw = math.atan(g.decoy_shift_radii * radius / tent.camera.mean_focal_length())
        poses = [(tent.pose.R, tent.pose.t), *decoys(tent.pose.R, tent.pose.t, yaw)]
        futs = [
            pool.submit(w_match_guided, feats.keypoints, feats.descriptors, R, t, tent.camera,
                        radius, cfg.match)
            for R, t in poses
        ]  # fmt: skip
        runs = [f.result() for f in futs]
        t1 = time.perf_counter()
        stages["guided_match"] = max(ms for _, ms in runs)
        hyp = CameraHypothesis(tent.camera, False, tent.focal_source)

        def pose_of(gm: Matches) -> PoseResult | None:
            return estimate_pose(feats.keypoints[gm.query_idx], st.points[gm.point_idx], hyp,
                                 cfg.pose, feats.scale)  # fmt: skip

        res = pose_of(runs[0][0])
        chance = max((r.inliers for r in map(pose_of, (gm for gm, _ in runs[1:])) if r), default=0)
        stages["guided_pose"] = (time.perf_counter() - t1) * 1e3
        diag["guided_correspondences"] = len(runs[0][0].query_idx)
        diag["guided_chance_inliers"] = chance
        if res is None:
            return False, {"reason": "no pose from guided matches"}
        need = max(cfg.pose.min_inliers, math.ceil(g.chance_factor * chance))
        if res.inliers < need or res.inlier_ratio < cfg.pose.min_inlier_ratio:
            return False, {
                "reason": f"guided: {res.inliers} inliers at ratio {res.inlier_ratio:.2f}, "
                f"{need} needed ({chance} by chance)",
                "inliers": res.inliers,
            }
        # Well determined, or "not found": the inliers must pin the camera's centre down
        # (a formal 2 px spread leaves it within `max_sigma_m`), and the pose from the
        # guided matches must stand where the tentative pose stood (the two are the same
        # evidence, looked at twice).
        sigma = centre_sigma_m(
            res, st.points[runs[0][0].point_idx], g.sigma_px * max(feats.scale, 1.0)
        )
        moved = float(np.linalg.norm(res.pose.center - tent.pose.center))
        diag["guided_sigma_m"], diag["guided_moved_m"] = round(sigma, 3), round(moved, 3)
        if sigma > g.max_sigma_m or moved > g.max_moved_m:
            return False, {
                "reason": f"guided: pose not well determined (centre spread {sigma:.2f} m, "
                f"{moved:.2f} m from the tentative pose)",
                "inliers": res.inliers,
            }
        bad = sanity_reason(res.pose, st.bounds, cfg.pose)
        if bad:
            return False, {"reason": bad, "inliers": res.inliers}
        diag.update(
            inlier_ratio=round(res.inlier_ratio, 3),
            focal_px=round(res.focal_px, 1),
            focal_source=res.focal_source,
            guided=True,
        )
        return True, _pose_fields(res)

    def _match_and_pose(
        self,
        st: _MapState,
        pool: MatcherPool,
        ex: Extracted,
        direct: bool,
        stages: dict,
        diag: dict,
        prefix: str,
    ) -> tuple[bool, dict]:
        """Matching (fanned out over the workers), pose and acceptance: (found, answer
        fields). `_retry` marks a failure that matching against more points may fix."""
        cfg = self.config
        feats = ex.features
        t_m0 = time.perf_counter()
        if direct:
            parts = [self._match_all(pool, feats.descriptors)]
        else:
            cands = [i for i, _ in ex.candidates]
            diag["candidates"] = [st.names[i] for i in cands]
            n = max(1, min(pool.workers, len(cands)))
            if cfg.matching == "points":
                futs = [
                    pool.submit(w_match_union, feats.descriptors, cands, j, n) for j in range(n)
                ]
                tops = [f.result() for f in futs]
                parts = [
                    (merge_top_two([t for t, _ in tops], cfg.match), max(ms for _, ms in tops))
                ]
            else:
                chunks = [cands[j::n] for j in range(n)]
                futs = [pool.submit(w_match, feats.descriptors, c, cfg.match) for c in chunks if c]
                parts = [f.result() for f in futs]
        t_m1 = time.perf_counter()
        matches: Matches = merge([p for p, _ in parts])
        stages[prefix + "match"] = max((ms for _, ms in parts), default=0.0)
        stages["queue_ipc"] += (t_m1 - t_m0) * 1e3 - stages[prefix + "match"]
        diag[prefix + "correspondences"] = len(matches.query_idx)
        if len(matches.query_idx) < cfg.pose.min_inliers:
            stages[prefix + "merge"] = (time.perf_counter() - t_m1) * 1e3
            n_m = len(matches.query_idx)
            return False, {
                "reason": f"no matching map photo ({n_m} matches)",
                "_retry": True,
                "_matches": matches,
            }
        t_p0 = time.perf_counter()
        stages[prefix + "merge"] = (t_p0 - t_m1) * 1e3
        p2d = feats.keypoints[matches.query_idx]
        p3d = st.points[matches.point_idx]
        hyps = camera_hypotheses(feats.prior, feats.width, feats.height, st.cameras)
        res, why = best_pose(p2d, p3d, hyps, cfg.pose, feats.scale, feats.width, feats.height)
        stages[prefix + "pose"] = (time.perf_counter() - t_p0) * 1e3
        if res is None:
            return False, {"reason": why, "_retry": why == "no pose found", "_matches": matches}
        diag.update(
            inlier_ratio=round(res.inlier_ratio, 3),
            focal_px=round(res.focal_px, 1),
            focal_source=res.focal_source,
        )
        if res.inliers < cfg.pose.min_inliers:
            return False, {
                "reason": f"too few inliers ({res.inliers})",
                "inliers": res.inliers,
                "_retry": True,
                "_matches": matches,
            }
        if res.inlier_ratio < cfg.pose.min_inlier_ratio:
            return False, {
                "reason": f"inlier ratio too low ({res.inlier_ratio:.2f})",
                "inliers": res.inliers,
                "_retry": True,
                "_matches": matches,
            }
        bad = sanity_reason(res.pose, st.bounds, cfg.pose)
        if bad:
            return False, {"reason": bad, "inliers": res.inliers}
        return True, _pose_fields(res)


def _pose_fields(res: PoseResult) -> dict:
    """The answer's fields of an accepted pose."""
    return {
        "position": [round(float(v), 4) for v in res.pose.center],
        "cam_from_world": res.pose.to_json(),
        "heading_deg": round(res.pose.heading_deg, 2),
        "inliers": res.inliers,
    }
