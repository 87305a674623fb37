"""The map's photos as the instructions need them (artefact `nav/views.npz`).

Camera poses and intrinsics of every registered photo, and a subset of 3D points with the
photos that observe each (CSR), so the query side chooses and draws instruction photos
without loading the COLMAP model.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.navigation.projection import Camera

VIEWS_FORMAT = "indoornav-views"
VIEWS_VERSION = 1


@dataclass
class Views:
    names: list[str]
    R: np.ndarray  # (M, 3, 3) cam_from_world rotations
    t: np.ndarray  # (M, 3)
    camera_idx: np.ndarray  # (M,) index into cameras
    cameras: list[Camera]
    points: np.ndarray  # (P, 3)
    obs_indptr: np.ndarray  # (P + 1,)
    obs_indices: np.ndarray  # images observing each point

    @property
    def centers(self) -> np.ndarray:
        return -np.einsum("mji,mj->mi", self.R, self.t)

    @property
    def forward(self) -> np.ndarray:
        return self.R[:, 2, :]

    def camera(self, i: int) -> Camera:
        return self.cameras[int(self.camera_idx[i])]

    def observers(self, point: int) -> np.ndarray:
        return self.obs_indices[self.obs_indptr[point] : self.obs_indptr[point + 1]]

    def on_floor(self, keep: np.ndarray, floor_y: float) -> Views:
        """The photos in `keep` (a mask) and the points they observe, in a frame whose
        floor is at y = 0 (one level of a map of several floors): x' = x - floor_y e_y,
        so each cam_from_world translation gains floor_y times its rotation's y column."""
        idx = np.flatnonzero(keep)
        remap = np.full(len(self.names), -1, np.int64)
        remap[idx] = np.arange(len(idx))
        n_pts = len(self.points)
        owner = np.repeat(np.arange(n_pts), np.diff(self.obs_indptr))  # nondecreasing
        seen = remap[self.obs_indices]
        ok = seen >= 0
        owner, indices = owner[ok], seen[ok]  # still grouped by point, in order
        pts = np.unique(owner)
        indptr = np.r_[0, np.cumsum(np.bincount(owner, minlength=n_pts)[pts])]
        return Views(
            names=[self.names[i] for i in idx],
            R=self.R[idx],
            t=self.t[idx] + floor_y * self.R[idx][:, :, 1],
            camera_idx=self.camera_idx[idx],
            cameras=self.cameras,
            points=self.points[pts].reshape(-1, 3) - [0.0, floor_y, 0.0],
            obs_indptr=indptr.astype(np.int64),
            obs_indices=indices.astype(np.int64),
        )

    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        np.savez_compressed(
            buf,
            format=np.array(VIEWS_FORMAT),
            version=np.array(VIEWS_VERSION),
            names=np.array(json.dumps(self.names)),
            R=self.R,
            t=self.t,
            camera_idx=self.camera_idx.astype(np.int32),
            cameras=np.array(json.dumps([c.to_json() for c in self.cameras])),
            points=self.points.astype(np.float32),
            obs_indptr=self.obs_indptr.astype(np.int64),
            obs_indices=self.obs_indices.astype(np.int32),
        )
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> Views:
        z = np.load(io.BytesIO(data), allow_pickle=False)
        if str(z["format"]) != VIEWS_FORMAT or int(z["version"]) != VIEWS_VERSION:
            raise ValueError(f"not a views file of version {VIEWS_VERSION}: rebuild navigation")
        return cls(
            names=json.loads(str(z["names"])),
            R=z["R"].astype(float),
            t=z["t"].astype(float),
            camera_idx=z["camera_idx"].astype(np.int64),
            cameras=[Camera.from_json(c) for c in json.loads(str(z["cameras"]))],
            points=z["points"].astype(float),
            obs_indptr=z["obs_indptr"].astype(np.int64),
            obs_indices=z["obs_indices"].astype(np.int64),
        )

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(self.to_bytes())
        return path

    @classmethod
    def load(cls, path: str | Path) -> Views:
        return cls.from_bytes(Path(path).read_bytes())


def views_from_reconstruction(rec, max_points: int = 200_000, seed: int = 0) -> Views:
    """Views of a pycolmap.Reconstruction (registered images only)."""
    cam_ids = sorted(rec.cameras)
    cam_index = {cid: k for k, cid in enumerate(cam_ids)}
    cameras = [Camera.from_pycolmap(rec.cameras[c]) for c in cam_ids]
    image_ids = sorted(i for i, im in rec.images.items() if im.has_pose)
    img_index = {iid: k for k, iid in enumerate(image_ids)}
    names, Rs, ts, cidx = [], [], [], []
    for iid in image_ids:
        im = rec.images[iid]
        pose = im.cam_from_world()
        names.append(im.name)
        Rs.append(pose.rotation.matrix())
        ts.append(np.asarray(pose.translation))
        cidx.append(cam_index[im.camera_id])
    pids = list(rec.points3D)
    if len(pids) > max_points:
        rng = np.random.default_rng(seed)
        pids = [pids[i] for i in sorted(rng.choice(len(pids), max_points, replace=False))]
    pts, indptr, indices = [], [0], []
    for pid in pids:
        p = rec.points3D[pid]
        obs = sorted({img_index[e.image_id] for e in p.track.elements if e.image_id in img_index})
        pts.append(p.xyz)
        indices.extend(obs)
        indptr.append(len(indices))
    return Views(
        names=names,
        R=np.array(Rs).reshape(-1, 3, 3),
        t=np.array(ts).reshape(-1, 3),
        camera_idx=np.array(cidx, dtype=np.int64),
        cameras=cameras,
        points=np.array(pts).reshape(-1, 3),
        obs_indptr=np.array(indptr, dtype=np.int64),
        obs_indices=np.array(indices, dtype=np.int64),
    )


def views_from_poses(
    names: list[str], R: np.ndarray, t: np.ndarray, camera: Camera, points: np.ndarray
) -> Views:
    """Views from known poses and a cloud (e.g. a scene's ground truth): a point is observed
    by every photo it projects into (no occlusion test: for development data only)."""
    R = np.asarray(R, float)
    t = np.asarray(t, float)
    points = np.asarray(points, float)
    obs: list[list[int]] = [[] for _ in range(len(points))]
    for m in range(len(names)):
        cam = points @ R[m].T + t[m]
        uv, ok = camera.img_from_cam(cam)
        ok &= (
            (uv[:, 0] >= 0)
            & (uv[:, 0] < camera.width)
            & (uv[:, 1] >= 0)
            & (uv[:, 1] < camera.height)
        )
        ok &= cam[:, 2] < 15.0
        for i in np.flatnonzero(ok):
            obs[i].append(m)
    indptr = np.concatenate([[0], np.cumsum([len(o) for o in obs])]).astype(np.int64)
    indices = np.array([m for o in obs for m in o], dtype=np.int64)
    return Views(
        list(names), R, t, np.zeros(len(names), np.int64), [camera], points, indptr, indices
    )
