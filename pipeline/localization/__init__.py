"""Localisation: one photo -> a pose in the map's world frame, or "not found" with a reason.

Stable API (services and the mapping step call these):

- `index.build_index(bundle_dir) -> Path`: writes the localisation index into a map bundle
  (`bundle_dir/index/index.npz` + `index.json`; idempotent). The mapping step calls it at the
  end of a build; `Localizer` builds it on load if a bundle lacks it.
- `Localizer(bundle_dir, map_version=None, config=None)`: loads one map version once into a
  pool of worker processes (`config.workers`, default one per core). Thread-safe; nothing is
  written per query.
  - `localize(image_bytes, name=None) -> dict`: DESIGN.md's /localize answer,
    `{"found": True, "position": [x,y,z], "cam_from_world": {"rotation": [w,x,y,z],
    "translation": [x,y,z]}, "heading_deg", "inliers", "map_version", "elapsed_ms"}` or
    `{"found": False, "reason", "map_version", "elapsed_ms"}` (plus `inliers` when a pose
    was found but rejected), and in both cases `stages_ms` (decode, resize, sift,
    retrieval, match, merge, pose, queue_ipc, total) and `diagnostics` (features, focal
    prior and source, candidates, correspondences, inlier ratio). Raises
    `query.BadImage` (a ValueError) when the bytes are not a readable JPEG/PNG: a 4xx.
  - `swap(bundle_dir, map_version=None)`: loads the new version first, then routes new
    queries to it; queries in flight finish on the old version, whose workers stop after.
  - `close()` (or use it as a context manager); `worker_memory()` -> [(pid, rss bytes)].
- `multi.combine_at_spot(answers) -> dict`: several photos taken at one spot -> one
  position with outlier rejection.
- `refmap.build_reference_map(...)`: a plain pycolmap map laid out like a bundle, for
  tests and benchmarks on photo sets the mapping step is not given.

Modules: query (decode, EXIF focal prior, resize, SIFT), index (built at map time),
matching (retrieval, 2D-3D matching), pool (worker processes holding the index), pose
(camera hypotheses, pycolmap absolute pose, acceptance), localizer, multi, kapture
(virtual-gallery's ground truth), refmap.
"""
