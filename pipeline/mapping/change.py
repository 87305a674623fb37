"""Change detection for refresh (issue 18): which of the map's old 3D points and photos
the new photos contradict.

An old point (no new photo observes it) is *looked at* by a new camera when it projects
into the photo 0.3 to `max_depth_m` in front, from within `view_angle_deg` of a direction
an old photo saw it from (SIFT matches do not reach further across viewpoints), and no
point that camera did observe lies `occlusion_m` nearer within `occlusion_px` of it
(something new may stand in front). Cameras miss points that are there, some points more
than others (far, oblique, on repetitive texture): how reliably a point is seen is
measured on the old photos that should see it by the same test, as the share that did
(Laplace's rule of succession: (seen + 1) / (should + 2)). A point missed by n new
cameras is still there with probability (1 - share)^n; below `alpha` it is contradicted
(a test at the usual 5% level, not a threshold chosen per scene). Points come in objects:
in a `voxel_m` cell where half of the looked-at old points are contradicted, all of them
are (what is left of a removed cabinet).

An old photo is retired when `photo_share` of its observed points are retired: what it
showed is gone (a moved table photographed close up), and it would keep localisation
matching against the old state. It is also retired, as superseded, when the new photos
observe `superseded_share` of the points it still holds: what it showed is in the newer
photos, and an area refreshed again and again would otherwise keep every visit's photos
(over three refreshes of the small scene's changed area the live bundle grew 5.7 -> 10.0
-> 14.4 -> 19.3 MB without this, and stays at 8.3-8.8 MB with it).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class ChangeOptions:
    max_depth_m: float = 6.0
    view_angle_deg: float = 30.0
    occlusion_px: float = 12.0
    occlusion_m: float = 0.3
    alpha: float = 0.05
    voxel_m: float = 0.25
    photo_share: float = 0.5
    superseded_share: float = 0.8


@dataclass
class ChangeReport:
    points_old: int  # old points (no new photo observes them)
    points_looked_at: int  # of those, seen by at least one new camera's view
    points_retired: list[int] = field(default_factory=list)  # point ids
    retired_xyz: list[list[float]] = field(default_factory=list)  # where they were (m)
    photos_retired: dict[str, str] = field(default_factory=dict)  # name -> reason
    seen_share_median: float = 0.0  # of the looked-at points, by the old photos

    def to_json(self) -> dict:
        return {
            "points_old": self.points_old,
            "points_looked_at": self.points_looked_at,
            "points_retired": len(self.points_retired),
            "retired_xyz": self.retired_xyz,
            "photos_retired": dict(sorted(self.photos_retired.items())),
            "seen_share_median": round(self.seen_share_median, 3),
        }


def _project(cam, R, t, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    Xc = X @ R.T + t
    z = Xc[:, 2]
    uv = np.full((len(X), 2), np.nan)
    front = z > 0.3
    if front.any():
        uv[front] = np.asarray(cam.img_from_cam(Xc[front]), float).reshape(-1, 2)
    return uv, z


def find_contradicted(rec, new_names: set[str], options: ChangeOptions | None = None):
    """The ChangeReport of `rec` (a pycolmap.Reconstruction holding the old photos and
    the new ones registered in one frame); it changes nothing."""
    o = options or ChangeOptions()
    images = {iid: im for iid, im in rec.images.items() if im.has_pose}
    new_ids = {iid for iid, im in images.items() if im.name in new_names}
    pids = np.array(sorted(rec.points3D), dtype=np.int64)
    X = np.array([rec.points3D[int(p)].xyz for p in pids]).reshape(-1, 3)
    tracks = [{e.image_id for e in rec.points3D[int(p)].track.elements} for p in pids]
    old_ids = set(images) - new_ids
    old_only = np.array([not (t & new_ids) for t in tracks], bool)  # no new photo saw it
    had_old = np.array([bool(t & old_ids) for t in tracks], bool)  # it was in the map
    centre = {iid: np.asarray(im.projection_center()) for iid, im in images.items()}
    cos_max = np.cos(np.radians(o.view_angle_deg))
    old_dirs: dict[int, np.ndarray] = {}  # unit directions its old photos saw it along

    def dirs_of(k: int) -> np.ndarray:
        if k not in old_dirs:
            d = np.array([X[k] - centre[j] for j in tracks[k] if j in old_ids]).reshape(-1, 3)
            old_dirs[k] = d / np.linalg.norm(d, axis=1, keepdims=True)
        return old_dirs[k]

    index = {int(p): k for k, p in enumerate(pids)}

    def views(iid: int, cand: np.ndarray) -> tuple[list[int], list[int]]:
        """The candidate points camera `iid` should see: those it observed, those it missed."""
        im = images[iid]
        cam = rec.cameras[im.camera_id]
        pose = im.cam_from_world()
        uv, z = _project(cam, pose.rotation.matrix(), np.asarray(pose.translation), X)
        inside = (
            cand & (z > 0.3) & (z < o.max_depth_m)
            & (uv[:, 0] > 0) & (uv[:, 0] < cam.width) & (uv[:, 1] > 0) & (uv[:, 1] < cam.height)
        )  # fmt: skip
        seen = np.array(
            [index[p.point3D_id] for p in im.points2D if p.has_point3D() and p.point3D_id in index],
            dtype=np.int64,
        )
        seen_uv, seen_z, seen_set = uv[seen], z[seen], set(seen.tolist())
        hit, missed = [], []
        for k in np.nonzero(inside)[0]:
            k = int(k)
            v = X[k] - centre[iid]
            v /= np.linalg.norm(v)
            if (dirs_of(k) @ v).max() < cos_max:
                continue  # its old photos saw it from elsewhere: SIFT would not match it
            if k in seen_set:
                hit.append(k)
                continue
            near = np.hypot(*(seen_uv - uv[k]).T) < o.occlusion_px
            if near.any() and (seen_z[near] < z[k] - o.occlusion_m).any():
                continue  # something nearer stands in front of it now
            missed.append(k)
        return hit, missed

    # What the new cameras should have seen of the old points and did not.
    missed_new = np.zeros(len(pids), np.int64)
    for iid in sorted(new_ids):
        _, missed = views(iid, had_old & old_only)
        missed_new[missed] += 1
    looked = missed_new > 0
    # How reliably each of those points is seen at all: by the old photos that should see
    # it (Laplace's rule of succession, so a point no old photo missed is not certain).
    should_old = np.zeros(len(pids), np.int64)
    seen_old = np.zeros(len(pids), np.int64)
    for iid in sorted(old_ids):
        hit, missed = views(iid, looked)
        seen_old[hit] += 1
        should_old[hit] += 1
        should_old[missed] += 1
    p_seen = (seen_old + 1.0) / (should_old + 2.0)
    log_p = missed_new * np.log(np.clip(1.0 - p_seen, 1e-9, 1.0))
    gone = old_only & looked & (log_p < np.log(o.alpha))
    # Objects, not points: a voxel mostly contradicted goes whole.
    cells = [tuple(c) for c in np.floor(X / o.voxel_m).astype(np.int64)]
    looked_per = Counter(c for c, m in zip(cells, looked & old_only, strict=True) if m)
    gone_per = Counter(c for c, m in zip(cells, gone, strict=True) if m)
    whole = {c for c, n in looked_per.items() if n >= 3 and gone_per[c] >= 0.5 * n}
    gone |= looked & old_only & np.array([c in whole for c in cells], bool)
    retired = [int(p) for p in pids[gone]]
    # Photos whose points are mostly retired, or mostly seen by the new photos too.
    gone_set = set(retired)
    seen_new = {int(p) for p, t in zip(pids, tracks, strict=True) if t & new_ids}
    photos: dict[str, str] = {}
    for iid, im in images.items():
        if iid in new_ids:
            continue
        obs = [p.point3D_id for p in im.points2D if p.has_point3D()]
        if obs:
            share = sum(p in gone_set for p in obs) / len(obs)
            kept = [p for p in obs if p not in gone_set]
            covered = sum(p in seen_new for p in kept) / len(kept) if kept else 0.0
            if share >= o.photo_share:
                photos[im.name] = f"{share:.0%} of what it showed is contradicted by the new photos"
            elif covered >= o.superseded_share:
                photos[im.name] = f"superseded: the new photos see {covered:.0%} of what it showed"
    return ChangeReport(
        points_old=int(old_only.sum()),
        points_looked_at=int((looked & old_only).sum()),
        points_retired=retired,
        retired_xyz=np.round(X[gone], 3).tolist(),
        photos_retired=photos,
        seen_share_median=float(np.median(p_seen[looked])) if looked.any() else 0.0,
    )


def retire(rec, report: ChangeReport) -> None:
    """Delete the contradicted points and deregister the retired photos from `rec`."""
    for p in report.points_retired:
        if rec.exists_point3D(p):
            rec.delete_point3D(p)
    by_name = {im.name: im for im in rec.images.values()}
    for name in report.photos_retired:
        im = by_name.get(name)
        if im is not None and im.has_pose:
            rec.deregister_frame(im.frame_id)
