"""Joining models that no photo links, through their GCPs.

Fragment merging (merge.py) joins models that photos can link. Two rooms whose only link
is a plain corridor stay apart however often the boundary is re-matched, yet when each
model holds 3 or more GCP photos, the GCPs put each in the world frame by itself. A model
whose GCPs agree with it (every one within the GCP inlier threshold after its own
similarity fit) is moved into that frame and added to the main model: its frames, images
and points as they are, no photo shared. Its placement relative to the rest is then as
good as the GCPs, which the build's warnings say. Photos registered in both (the mapper's
models may overlap) keep the main model's pose; two other models that overlap by 3
photos or more are joined by those photos first (one room split in two models, each
with too few GCPs of its own). A model whose GCPs disagree with it is
left out as before.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.mapping.georef import GCP, Similarity, camera_centres, robust_similarity, umeyama


@dataclass
class GcpJoin:
    photos: int
    gcps: list[str]
    residual_max_m: float

    def to_json(self) -> dict:
        return dict(self.__dict__)


def gcp_join_warning(j: GcpJoin) -> str:
    return (
        f"a model of {j.photos} photos that no photo links to the rest was joined through its "
        f"GCPs alone ({', '.join(j.gcps)}; worst residual {j.residual_max_m:.3f} m): where it "
        "meets the rest is only as good as the GCPs"
    )


def _fit(rec, gcps: Sequence[GCP], threshold_m: float):
    """The model's similarity onto its GCPs when 3+ of them agree with it, else None."""
    centres = camera_centres(rec)
    mine = [g for g in gcps if g.name in centres]
    if len(mine) < 3:
        return None, mine, None
    src = np.array([centres[g.name] for g in mine])
    dst = np.array([g.xyz for g in mine])
    T, mask = robust_similarity(src, dst, threshold_m)
    res = np.linalg.norm(T.apply(src) - dst, axis=1)
    if not mask.all() or float(res.max()) > threshold_m:
        return None, mine, res
    return T, mine, res


def _into(T0: Similarity, T: Similarity) -> Similarity:
    """T0's inverse after T: x -> T0^-1(T(x))."""
    R = T0.R.T @ T.R
    return Similarity(T.scale / T0.scale, R, T0.R.T @ (T.t - T0.t) / T0.scale)


def add_model(main, other) -> int:
    """Add `other`'s registered frames, images and 3D points to `main`; both come from
    one database, so their ids agree. A photo registered in both (the mapper's models may
    overlap) keeps `main`'s pose and points: `other`'s points lose its observations, and
    those left with fewer than two go. Returns the photos added."""
    import pycolmap

    shared = {i for i in other.reg_image_ids() if main.exists_image(i) and main.image(i).has_pose}

    for cid, cam in other.cameras.items():
        if not main.exists_camera(cid):
            main.add_camera(cam)
    for rid, rig in other.rigs.items():
        if not main.exists_rig(rid):
            main.add_rig(rig)
    added = 0
    for fid in other.reg_frame_ids():
        frame = other.frame(fid)
        if any(d.id in shared for d in frame.data_ids):
            continue
        added += 1
        if main.exists_frame(fid):  # a model in memory knows every frame, unregistered
            main.frame(fid).rig_from_world = frame.rig_from_world
        else:
            new = pycolmap.Frame()
            new.frame_id = fid
            new.rig_id = frame.rig_id
            for d in frame.data_ids:
                new.add_data_id(d)
            new.rig_from_world = frame.rig_from_world
            main.add_frame(new)
            for d in frame.data_ids:
                im = other.image(d.id)
                xy = np.array([p.xy for p in im.points2D], dtype=float).reshape(-1, 2)
                image = pycolmap.Image(
                    name=im.name, keypoints=xy, camera_id=im.camera_id, image_id=im.image_id
                )
                image.frame_id = fid
                main.add_image(image)
        main.register_frame(fid)
    for pt in other.points3D.values():
        track = pt.track
        if shared:
            kept = [e for e in track.elements if e.image_id not in shared]
            if len(kept) < 2:
                continue
            track = pycolmap.Track(kept)
        main.add_point3D(pt.xyz, track, pt.color)
    return added


def join_overlapping(models: list, min_shared: int = 3, max_misfit: float = 0.02) -> list:
    """The other models (not the first) joined where they share photos: the mapper's
    models may overlap (COLMAP's max_model_overlap), and two overlapping models of one
    room are one model. A model sharing `min_shared` or more registered photos with an
    earlier one is moved onto it by those photos' camera centres (least squares), when
    they fit within `max_misfit` of their spread, and added to it."""
    if len(models) < 3:
        return models
    out = [models[0], models[1]]
    for m in models[2:]:
        cm = camera_centres(m)
        for target in out[1:]:
            ct = camera_centres(target)
            shared = sorted(set(cm) & set(ct))
            if len(shared) < min_shared:
                continue
            src, dst = np.array([cm[n] for n in shared]), np.array([ct[n] for n in shared])
            T = umeyama(src, dst)
            spread = float(np.sqrt(((dst - dst.mean(0)) ** 2).sum(1).mean()))
            misfit = float(np.sqrt(((T.apply(src) - dst) ** 2).sum(1).mean()))
            if spread > 0 and misfit <= max_misfit * spread:
                m.transform(T.to_pycolmap())
                add_model(target, m)
                break
        else:
            out.append(m)
    return out


def join_by_gcps(
    models: list, gcps: Sequence[GCP] | None, threshold_m: float
) -> tuple[list, list[GcpJoin]]:
    """Models (largest first) with every other model that its GCPs place joined into the
    first (in the first's frame, where the GCPs put it relative to the first); and what
    was joined. Without 3 agreeing GCPs in the first model nothing changes."""
    if not gcps or len(models) < 2:
        return models, []
    main = models[0]
    T0, _, _ = _fit(main, gcps, threshold_m)
    if T0 is None:
        return models, []
    models = join_overlapping(models)
    joined: list[GcpJoin] = []
    rest = []
    for m in models[1:]:
        T, mine, res = _fit(m, gcps, threshold_m)
        if T is None:
            rest.append(m)
            continue
        # Into the main model's own frame (its GCPs' frame through T0's inverse): the
        # georeferencing after the join fits the map's transform on every GCP.
        m.transform(_into(T0, T).to_pycolmap())
        added = add_model(main, m)
        if added:
            joined.append(GcpJoin(added, [g.name for g in mine], round(float(res.max()), 4)))
    return [main, *rest], joined
