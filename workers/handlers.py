"""Plain job handlers: fetch the photos, build or grow the map, build its navigation,
publish the version. The one orchestration of a map build: workers.tasks calls it for
queued jobs, `indoornav build`/`grow` in process (with records that print), tests directly.

Jobs on one map never overlap: a handler holds the map's lease (contracts.mapstore.MapLock)
from before it reads CURRENT until it has published. A grow publishes by compare-and-set
from the version it grew; if CURRENT moved anyway (its lease ran out while it stalled),
it grows again onto the new version instead of dropping the other job's photos.

Every step is idempotent so that a retried or redelivered job is safe:
- the job's scratch directory is keyed by job id; the photo set's check is kept there (the
  photos stay in the store: the Ray tasks read them from it, on any node);
- a step that finished leaves a marker (`<step>.done`) and is skipped on the next attempt;
- a published job leaves `maps/{map}/jobs/{job_id}.json` in the store, and a redelivered
  message of such a job answers with the recorded result instead of publishing again.

A job an operator cancelled is dropped when it is picked up and stops at the next step
when it is running; it never publishes.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path, PurePosixPath
from typing import Any

from contracts import mapstore
from contracts.photos import StoreConfig, StorePhoto
from contracts.queue import JobRecords
from contracts.schemas import BuildJobMessage, MergeJobMessage, NavigationJobMessage
from contracts.settings import Settings
from contracts.storage import LocalStore, ObjectStore, open_store


class JobFailed(Exception):
    """The job cannot succeed (bad input, or the pipeline says no); the text says why."""


class JobCancelled(Exception):
    """An operator cancelled the job; its record already says so."""


@dataclass
class JobContext:
    records: JobRecords
    job_id: str

    def log(self, line: str) -> None:
        self.records.log(self.job_id, line)

    def check_cancelled(self, before: str) -> None:
        if self.records.is_cancelled(self.job_id):
            self.log(f"cancelled: stopped before {before}")
            raise JobCancelled(self.job_id)

    def stage(self, name: str, progress: float, line: str | None = None) -> None:
        self.records.progress(self.job_id, name, progress, line)

    def span(self, name: str, lo: float, hi: float) -> Callable[..., None]:
        """A progress callback for one pipeline stage, mapped onto [lo, hi] of the job.

        Accepts `(fraction)`, `(fraction, message)` or `(stage, fraction, message)`, which
        covers the pipeline's callbacks without the pipeline knowing about jobs.
        """
        last = [0.0]

        def report(*args: Any) -> None:
            sub, frac, msg = name, 0.0, None
            if len(args) == 1:
                frac = args[0]
            elif len(args) == 2:
                frac, msg = args
            elif len(args) >= 3:
                sub, frac, msg = args[0], args[1], args[2]
            frac = min(1.0, max(0.0, float(frac)))
            p = lo + (hi - lo) * frac
            # Write every line, but throttle bare progress ticks to a useful rate.
            now = time.monotonic()
            if msg or now - last[0] > 0.25 or frac >= 1.0:
                last[0] = now
                stage = name if sub == name else f"{name}:{sub}"
                self.stage(stage, p, str(msg) if msg else None)

        return report


def _marker(work: Path, step: str) -> Path:
    return work / f"{step}.done"


# How long a job's lease on its map lasts without renewal, and how often a rebased grow
# may find CURRENT moved again before it gives up.
LEASE_S = 60.0
MAX_REBASES = 3


@contextlib.contextmanager
def map_lease(
    store: ObjectStore, map_id: str, ctx: JobContext, what: str, wait_s: float = 0.0
) -> Iterator[mapstore.MapLock]:
    """The map's lease for the job, held while the body runs. Busy: MapBusy at once
    (a worker requeues the job) or after waiting up to `wait_s` (the command line)."""
    owner = f"{ctx.job_id}/{uuid.uuid4().hex[:8]}"  # a redelivered copy is another owner
    lock = mapstore.MapLock(store, map_id, owner, what=f"{what} {ctx.job_id}", lease_s=LEASE_S)

    def told(busy: mapstore.MapBusy) -> None:
        ctx.log(f"waiting: {busy}")

    lock.wait(wait_s, told) if wait_s > 0 else lock.acquire()
    try:
        yield lock
    finally:
        lock.release()


def check_photo(data: bytes, max_pixels: int = 60_000_000) -> str | None:
    """None when the bytes are a photo the pipeline can read, else why not. The header
    is checked against the pixel limit before anything is decoded (pipeline.imagecheck):
    a decompression bomb in the store must not take the worker down."""
    from pipeline.imagecheck import PhotoRejected, inspect_photo

    try:
        inspect_photo(data, max_pixels=max_pixels)
    except PhotoRejected as exc:
        return exc.message
    return None


def fetch_photos(
    store: ObjectStore,
    keys: list[str],
    dest: Path,
    ctx: JobContext,
    lo: float,
    hi: float,
    max_pixels: int = 60_000_000,
    config: StoreConfig | None = None,
) -> tuple[list[StorePhoto], list[dict[str, str]]]:
    """Check the photo set in the store; the good photos as StorePhoto objects, which the
    pipeline's Ray tasks read from the store themselves, on whichever node they run.

    Each photo is read and checked (check_photo), and kept nowhere: no directory is shared
    with the Ray nodes, and the mapper stages its own copies. The outcome is kept in the
    job's own scratch (`dest`/checked.json), so a retried job does not read the set again.
    A corrupt photo is reported in the log and skipped, never fatal. `config`: how the Ray
    tasks open `store` (a local store's is its directory).
    """
    if config is None:
        if not isinstance(store, LocalStore):
            raise TypeError("fetch_photos needs the StoreConfig of a store that is not local")
        config = StoreConfig.for_local(store)
    record = dest / "checked.json"
    checked = json.loads(record.read_text()) if record.exists() else None
    if checked is None or checked["keys"] != keys:
        checked = _check_photos(store, keys, ctx, lo, hi, max_pixels)
        dest.mkdir(parents=True, exist_ok=True)
        tmp = record.with_name(record.name + ".part")
        tmp.write_text(json.dumps(checked))
        tmp.replace(record)
    else:
        for s in checked["skipped"]:
            ctx.log(f"skipped {s['name']}: {s['reason']}")
    good = [StorePhoto.of(key, config) for key in checked["good"]]
    skipped = checked["skipped"]
    ctx.stage("download", hi, f"{len(good)} photos ready, {len(skipped)} skipped")
    return good, skipped


def _check_photos(
    store: ObjectStore, keys: list[str], ctx: JobContext, lo: float, hi: float, max_pixels: int
) -> dict[str, Any]:
    good: list[str] = []
    skipped: list[dict[str, str]] = []
    report = ctx.span("download", lo, hi)
    for i, key in enumerate(keys):
        name = PurePosixPath(key).name
        problem = check_photo(store.get_bytes(key), max_pixels)
        if problem:
            skipped.append({"name": name, "reason": problem})
            ctx.log(f"skipped {name}: {problem}")
        else:
            good.append(key)
        report((i + 1) / len(keys))
    return {"keys": keys, "good": good, "skipped": skipped}


def _mapping():
    try:
        from pipeline import mapping
    except ImportError as exc:
        raise JobFailed(f"map building is not available in this version ({exc})") from None
    return mapping


def _navigation_builder():
    """pipeline.navigation's build function, or None when this version has none."""
    try:
        from pipeline.navigation.build import build_navigation
    except ImportError:
        return None
    return build_navigation


def _summary_dict(summary: Any) -> dict[str, Any]:
    if summary is None:
        return {}
    if hasattr(summary, "to_json"):
        return summary.to_json()
    if hasattr(summary, "model_dump"):
        return summary.model_dump(mode="json")
    import dataclasses

    if dataclasses.is_dataclass(summary):
        return json.loads(json.dumps(dataclasses.asdict(summary), default=str))
    return dict(summary)


def _navigation_step(bundle: Path, work: Path, ctx: JobContext, lo: float, hi: float) -> dict:
    build_navigation = _navigation_builder()
    if build_navigation is None:
        ctx.log("navigation: not available in this version; the map has no route data")
        return {"available": False}
    done = _marker(work, "navigation")
    if done.exists():
        ctx.stage("navigation", hi, "navigation already built by an earlier attempt")
        return json.loads(done.read_text())
    ctx.stage("navigation", lo, "building floor plan and navigation mesh")
    try:
        nav = _summary_dict(build_navigation(bundle))
    except ValueError as exc:
        # The map still localises without navigation: publish it and say why routes fail.
        nav = {"available": False, "reason": f"navigation build failed: {exc}"}
    if nav.get("available") is False:
        ctx.log(f"navigation: none for this version ({nav.get('reason')})")
    done.write_text(json.dumps(nav, default=str))
    ctx.stage("navigation", hi, "navigation built")
    return nav


def _publish(
    store: ObjectStore,
    map_id: str,
    bundle: Path,
    ctx: JobContext,
    result: dict[str, Any],
    expected: str | None = mapstore.ANY,
) -> dict[str, Any]:
    """Publish the bundle; CURRENT moves from `expected` (CurrentMoved if it is not)."""
    ctx.check_cancelled("publishing")
    # A redelivered copy of this job (its first worker outlived the visibility timeout)
    # may have published meanwhile: then this one only repeats its answer.
    done = mapstore.published_job(store, map_id, ctx.job_id)
    if done is not None:
        ctx.log(f"version {done.get('version')} already published by another attempt")
        return done
    ctx.stage("publish", 0.96, "publishing the map version")
    version = mapstore.publish(store, map_id, bundle, expected=expected, owner=ctx.job_id)
    result = {**result, "map_id": map_id, "version": version}
    # Written after the version: from here on a redelivered message only repeats this answer.
    mapstore.record_published_job(store, map_id, ctx.job_id, result)
    ctx.stage("publish", 0.99, f"published {map_id} version {version}")
    return result


def run_build(
    msg: BuildJobMessage,
    ctx: JobContext,
    settings: Settings,
    *,
    options: Any = None,
    wait_s: float = 0.0,
) -> dict[str, Any]:
    """A build (first photo set, or a rebuild) or a grow (a later set) job. `options`:
    pipeline.mapping.BuildOptions (the defaults when None); `wait_s`: how long to wait
    for another job's lease on the map (0: MapBusy at once, for the queue to retry)."""
    store = open_store(settings)
    return _once(store, msg.map_id, ctx, f"{msg.mode} job", wait_s,
                 lambda: _run_build_locked(msg, ctx, settings, store, options))  # fmt: skip


def _once(
    store: ObjectStore,
    map_id: str,
    ctx: JobContext,
    what: str,
    wait_s: float,
    run: Callable[[], dict[str, Any]],
) -> dict[str, Any]:
    """`run` under the map's lease, unless this job already published (a redelivered
    message, or another attempt that finished while this one waited for the lease)."""
    ctx.check_cancelled("starting")
    done = mapstore.published_job(store, map_id, ctx.job_id)
    if done is None:
        with map_lease(store, map_id, ctx, what, wait_s):
            done = mapstore.published_job(store, map_id, ctx.job_id)  # while we waited
            if done is None:
                return run()
    ctx.log(f"this job already published version {done.get('version')}; nothing to redo")
    ctx.records.succeed(ctx.job_id, done)
    return done


def _run_build_locked(
    msg: BuildJobMessage, ctx: JobContext, settings: Settings, store: ObjectStore, options: Any
) -> dict[str, Any]:
    attempt = ctx.records.start(ctx.job_id)
    ctx.log(f"attempt {attempt}: {msg.mode} of map {msg.map_id} from photo set {msg.photoset_id}")
    mapping = _mapping()
    work = settings.scratch / "jobs" / ctx.job_id
    photos, skipped = fetch_photos(
        store, msg.photo_keys, work / "photos", ctx, 0.0, 0.08, settings.max_image_pixels,
        config=StoreConfig.from_settings(settings),
    )  # fmt: skip
    for r in msg.refused:
        reason = f"refused at upload: {r.get('reason')}"
        skipped.append({"name": str(r.get("name")), "reason": reason})
        ctx.log(f"skipped {r.get('name')}: {reason}")
    if not photos:
        raise JobFailed(
            f"no readable photo in the set ({len(skipped)} skipped as corrupt or not images)"
        )
    gcp = None
    if msg.gcp_key:
        gcp = work / "gcp.csv"
        store.get_file(msg.gcp_key, gcp)

    bundle = work / "bundle"
    for _ in range(MAX_REBASES + 1):
        done_build = _marker(work, "build")
        ctx.check_cancelled("the build")
        if done_build.exists():
            summary = json.loads(done_build.read_text())
            ctx.stage("build", 0.8, "map already built by an earlier attempt")
        else:
            shutil.rmtree(bundle, ignore_errors=True)
            if msg.mode == "build":
                summary = _build(mapping, photos, gcp, bundle, ctx, options)
            else:
                summary = _grow(mapping, store, photos, gcp, bundle, work, msg, ctx, options)
            done_build.write_text(json.dumps(summary, default=str))

        ctx.check_cancelled("the navigation")
        nav = _navigation_step(bundle, work, ctx, 0.8, 0.95)
        result = {
            "mode": msg.mode,
            "photoset_id": msg.photoset_id,
            "photos_given": len(msg.photo_keys),
            "photos_skipped": skipped,
            "summary": summary,
            "navigation": nav,
        }
        # A build replaces the map (CURRENT moves unless a newer version is current);
        # a grow must land on the version it grew, or grow again.
        expected = summary.get("grown_from") if msg.mode != "build" else mapstore.ANY
        try:
            result = _publish(store, msg.map_id, bundle, ctx, result, expected)
        except mapstore.CurrentMoved as moved:
            ctx.log(f"{moved}; growing again onto version {moved.found}")
            for step in ("build", "navigation"):
                _marker(work, step).unlink(missing_ok=True)
            continue
        ctx.records.succeed(ctx.job_id, result)
        shutil.rmtree(work, ignore_errors=True)
        return result
    raise JobFailed(f"CURRENT of map {msg.map_id!r} kept moving: gave up after rebasing")


# Share of a build's time each stage of pipeline.mapping takes (measured on the small
# scene, roughly): the job's progress bar moves evenly instead of jumping at the end.
_BUILD_STAGES = {
    "features": 0.25,
    "retrieval": 0.03,
    "matching": 0.35,
    "mapping": 0.25,
    "merging": 0.05,
    "georeferencing": 0.02,
    "bundle": 0.05,
}


class StageProgress:
    """pipeline.mapping's `progress(stage, done, total)` mapped onto [lo, hi] of the job."""

    def __init__(self, ctx: JobContext, job_stage: str, lo: float, hi: float):
        self.ctx, self.job_stage, self.lo, self.hi = ctx, job_stage, lo, hi
        self.started: list[str] = []
        self._last = 0.0
        self._max = 0.0

    def __call__(self, stage: str, done: int, total: int) -> None:
        if stage not in self.started:
            self.started.append(stage)
            line = f"{self.job_stage}: {stage}" + (f" ({total} items)" if total else "")
        else:
            line = None
        before = sum(_BUILD_STAGES.get(s, 0.02) for s in self.started[:-1])
        share = _BUILD_STAGES.get(stage, 0.02)
        frac = before + share * (done / total if total else 0.0)
        frac = min(1.0, frac / sum(_BUILD_STAGES.values()))
        # A stage entered again (merging rounds) must not move the bar backwards.
        frac = self._max = max(frac, self._max)
        now = time.monotonic()
        if line or now - self._last > 0.5 or (total and done == total):
            self._last = now
            if total and done == total and line is None:
                line = f"{self.job_stage}: {stage} {done}/{total}"
            self.ctx.stage(f"{self.job_stage}:{stage}", self.lo + (self.hi - self.lo) * frac, line)


def _build(mapping, photos, gcp, bundle, ctx, options) -> dict[str, Any]:
    ctx.stage("build", 0.08, f"building map from {len(photos)} photos")
    progress = StageProgress(ctx, "build", 0.08, 0.8)
    try:
        summary = mapping.build_map(
            photos, bundle, gcp=gcp, options=options or mapping.BuildOptions(), progress=progress
        )
    except ValueError as exc:  # BuildError, GCPError: the photos cannot make a map
        raise JobFailed(f"build failed: {exc}") from exc
    out = _summary_dict(summary)
    for f in out.get("failures", []):
        ctx.log(f"build skipped {f.get('name')}: {f.get('reason')}")
    for w in out.get("warnings", []):
        ctx.log(f"build warning: {w}")
    ctx.log(
        f"build: {out.get('photos_registered')}/{out.get('photos_given')} photos registered, "
        f"{out.get('points')} points, {out.get('fragments')} fragment(s), "
        f"metric={out.get('metric')}"
    )
    return out


def _grow(mapping, store, photos, gcp, bundle, work, msg, ctx, options) -> dict[str, Any]:
    """Grow, or refresh (msg.mode): the current version with the new photos."""
    from pipeline.mapbundle import REPORT
    from pipeline.mapping.grow import GrowOptions
    from pipeline.mapping.refresh import RefreshOptions, refresh_map

    base_version = mapstore.current(store, msg.map_id)
    if base_version is None:
        raise JobFailed(f"map {msg.map_id!r} has no published version to grow")
    base = work / f"base-{base_version}"
    if not _marker(work, f"fetch-{base_version}").exists():
        shutil.rmtree(base, ignore_errors=True)
        mapstore.fetch(store, msg.map_id, base_version, base)
        _marker(work, f"fetch-{base_version}").touch()
    verb = {"grow": "growing", "refresh": "refreshing"}[msg.mode]
    ctx.stage(msg.mode, 0.1, f"{verb} version {base_version} with {len(photos)} photos")
    grow_options = GrowOptions() if options is None else replace(GrowOptions(), build=options)
    progress = StageProgress(ctx, msg.mode, 0.1, 0.8)
    try:
        if msg.mode == "refresh":
            summary = refresh_map(base, photos, bundle, gcp=gcp, progress=progress,
                                  options=RefreshOptions(grow=grow_options))  # fmt: skip
        else:
            summary = mapping.grow_map(
                base, photos, bundle, gcp=gcp, options=grow_options, progress=progress
            )
    except ValueError as exc:  # GrowError, GCPError
        raise JobFailed(f"{msg.mode} failed: {exc}") from exc
    out = {"grown_from": base_version, **_summary_dict(summary)}
    if msg.mode == "refresh":
        change = json.loads((bundle / REPORT).read_text()).get("change") or {}
        # Where each retired point was stays in the bundle's report.json, not in the job.
        out["change"] = {k: v for k, v in change.items() if k != "retired_xyz"}
        ctx.log(
            f"refresh: {change.get('points_retired', 0)} of {change.get('points_old', 0)} old "
            f"points and {len(change.get('photos_retired', {}))} photos retired as contradicted"
        )
        for name, why in change.get("photos_retired", {}).items():
            ctx.log(f"refresh retired {name}: {why}")
    return out


def run_merge(
    msg: MergeJobMessage,
    ctx: JobContext,
    settings: Settings,
    *,
    options: Any = None,
    wait_s: float = 0.0,
) -> dict[str, Any]:
    """Merge the current versions of two maps into a new map (pipeline/mapping/
    merge_maps.py): the first map's photos and frame, the second's photos grown into it.
    `options`: pipeline.mapping.BuildOptions (the defaults when None)."""
    store = open_store(settings)
    return _once(store, msg.map_id, ctx, "merge job", wait_s,
                 lambda: _run_merge_locked(msg, ctx, settings, store, options))  # fmt: skip


def _run_merge_locked(
    msg: MergeJobMessage, ctx: JobContext, settings: Settings, store: ObjectStore, options: Any
) -> dict[str, Any]:
    from pipeline.mapping.grow import GrowOptions
    from pipeline.mapping.merge_maps import MergeError, MergeOptions, merge_maps, merged_names

    attempt = ctx.records.start(ctx.job_id)
    a_id, b_id = msg.sources
    ctx.log(f"attempt {attempt}: merge of maps {a_id} and {b_id} into {msg.map_id}")
    if msg.map_id in (a_id, b_id):
        raise JobFailed(f"merge into a new map: {msg.map_id!r} is one of the maps merged")
    if mapstore.current(store, msg.map_id) is not None:
        raise JobFailed(f"map {msg.map_id!r} exists already: merge into a new map id")
    work = settings.scratch / "jobs" / ctx.job_id
    bundles, versions = {}, {}
    for i, m in enumerate((a_id, b_id)):
        v = mapstore.current(store, m)
        if v is None:
            raise JobFailed(f"map {m!r} has no published version to merge")
        versions[m], bundles[m] = v, work / f"{m}-{v}"
        if not _marker(work, f"fetch-{m}-{v}").exists():
            shutil.rmtree(bundles[m], ignore_errors=True)
            ctx.stage("fetch", 0.02 + 0.03 * i, f"fetching {m} version {v}")
            mapstore.fetch(store, m, v, bundles[m])
            _marker(work, f"fetch-{m}-{v}").touch()

    def kept(m: str) -> list[str]:  # the version's photos, less those a refresh retired
        rows = json.loads((bundles[m] / "photos.json").read_text())
        return [r["name"] for r in rows if r.get("state") != "retired"]

    names_a, names_b = kept(a_id), kept(b_id)
    mopts = (
        MergeOptions()
        if options is None
        else MergeOptions(grow=replace(GrowOptions(), build=options))
    )
    renamed = merged_names(names_a, names_b, mopts.rename_prefix)
    # Both maps' photos go into the new map as one photo set (route instruction photos
    # and later grows read them there); copying again on a retry overwrites the same keys.
    k = mapstore.Keys(msg.map_id)
    photoset = f"merge-{ctx.job_id[:12]}"
    copied: list[str] = []
    photos_b: list[StorePhoto] = []
    config = StoreConfig.from_settings(settings)
    total = len(names_a) + len(names_b)
    report = ctx.span("copy", 0.05, 0.1)
    for src, names in ((a_id, names_a), (b_id, names_b)):
        index = mapstore.photo_index(store, src)
        for name in names:
            if name not in index:
                ctx.log(f"{src}: photo {name} is not in the store; left out")
                continue
            final = renamed.get(name, name) if src == b_id else name
            key = k.photo(photoset, final)
            store.put_bytes(key, store.get_bytes(index[name]))
            copied.append(key)
            if src == b_id:
                photos_b.append(StorePhoto(name, key, config))  # named as in map b
            report(len(copied) / total)
    for old, new in renamed.items():
        ctx.log(f"{b_id}: photo {old} joins as {new} (the name is taken in {a_id})")
    bundle = work / "bundle"

    def stop_if_cancelled(before: str) -> None:
        # a cancelled merge leaves no photos behind (they would list the new map)
        try:
            ctx.check_cancelled(before)
        except JobCancelled:
            mapstore.forget(store, copied)
            raise

    done_build = _marker(work, "build")
    if done_build.exists():
        summary = json.loads(done_build.read_text())
    else:
        stop_if_cancelled("the merge")
        shutil.rmtree(bundle, ignore_errors=True)
        ctx.stage("merge", 0.1, f"growing {len(photos_b)} photos of {b_id} into {a_id}")
        try:
            s, merge = merge_maps(bundles[a_id], bundles[b_id], photos_b, bundle, mopts,
                                  progress=StageProgress(ctx, "merge", 0.1, 0.8))  # fmt: skip
        except ValueError as exc:  # MergeError, GCPError
            mapstore.forget(store, copied)
            reason = str(exc) if isinstance(exc, MergeError) else f"merge failed: {exc}"
            raise JobFailed(f"merge refused: {reason}") from exc
        summary = {"merged_from": {a_id: versions[a_id], b_id: versions[b_id]},
                   "merge": merge.to_json(), **_summary_dict(s)}  # fmt: skip
        done_build.write_text(json.dumps(summary, default=str))
    ctx.log(
        f"merge: {summary['merge']['joined_b']} of {summary['merge']['registered_b']} "
        f"registered photos of {b_id} joined {a_id}; {summary.get('photos_registered')}/"
        f"{summary.get('photos_given')} photos in the map, {summary.get('fragments')} fragment(s), "
        f"metric={summary.get('metric')}"
    )
    stop_if_cancelled("the navigation")
    nav = _navigation_step(bundle, work, ctx, 0.8, 0.95)
    result = {"mode": "merge", "sources": list(msg.sources), "summary": summary,
              "navigation": nav}  # fmt: skip
    try:
        result = _publish(store, msg.map_id, bundle, ctx, result, expected=None)
    except mapstore.CurrentMoved as moved:
        raise JobFailed(f"map {msg.map_id!r} got a version while merging: {moved}") from None
    ctx.records.succeed(ctx.job_id, result)
    shutil.rmtree(work, ignore_errors=True)
    return result


def run_navigation(
    msg: NavigationJobMessage, ctx: JobContext, settings: Settings
) -> dict[str, Any]:
    """Rebuild the navigation artefacts of a version and publish the result as a new one."""
    store = open_store(settings)
    ctx.check_cancelled("starting")
    done = mapstore.published_job(store, msg.map_id, ctx.job_id)
    if done is None:
        if _navigation_builder() is None:
            raise JobFailed("navigation is not available in this version")
        with map_lease(store, msg.map_id, ctx, "navigation job"):
            done = mapstore.published_job(store, msg.map_id, ctx.job_id)
            if done is None:
                return _run_navigation_locked(msg, ctx, settings, store)
    ctx.records.succeed(ctx.job_id, done)
    return done


def _run_navigation_locked(
    msg: NavigationJobMessage, ctx: JobContext, settings: Settings, store: ObjectStore
) -> dict[str, Any]:
    attempt = ctx.records.start(ctx.job_id)
    ctx.log(f"attempt {attempt}: navigation of map {msg.map_id}")
    work = settings.scratch / "jobs" / ctx.job_id
    bundle = work / "bundle"
    for _ in range(MAX_REBASES + 1):
        version = msg.version or mapstore.current(store, msg.map_id)
        if version is None:
            raise JobFailed(f"map {msg.map_id!r} has no published version")
        if not _marker(work, f"fetch-{version}").exists():
            shutil.rmtree(bundle, ignore_errors=True)
            ctx.stage("fetch", 0.05, f"fetching version {version}")
            mapstore.fetch(store, msg.map_id, version, bundle)
            _marker(work, "navigation").unlink(missing_ok=True)
            _marker(work, f"fetch-{version}").touch()
        nav = _navigation_step(bundle, work, ctx, 0.1, 0.9)
        result = {"from_version": version, "navigation": nav}
        try:
            # From the version it was built on: never roll a newer version back.
            result = _publish(store, msg.map_id, bundle, ctx, result, expected=version)
        except mapstore.CurrentMoved as moved:
            if msg.version is not None:
                raise JobFailed(str(moved)) from None
            ctx.log(f"{moved}; building the navigation of version {moved.found}")
            continue
        ctx.records.succeed(ctx.job_id, result)
        shutil.rmtree(work, ignore_errors=True)
        return result
    raise JobFailed(f"CURRENT of map {msg.map_id!r} kept moving: gave up after rebasing")
