"""Reads the kapture 1.1 text sample of virtual-gallery (../shared/datasets/virtual-gallery).

Its world frame has +Y pointing down (the cameras sit at y = -1.65); DESIGN.md's world frame
has +Y up. `Y_UP` (a 180 degree turn about x, so still right-handed) maps one to the other,
and every pose returned here is already in the +Y-up frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.geometry import Pose, matrix_from_quat

Y_UP = np.diag([1.0, -1.0, -1.0])
MAPPING_ROOT = "mapping/sensors/records_data/training/gallery_light1_loop1/frames/rgb"
QUERY_ROOT = "query/sensors/records_data/testing/gallery_light1_occlusion1/frames/rgb"


@dataclass(frozen=True)
class KaptureView:
    name: str  # relative to the images root
    path: Path
    pose: Pose  # cam_from_world in the +Y-up frame
    intrinsics: tuple[str, int, int, list[float]]  # model, width, height, params


def _rows(path: Path) -> list[list[str]]:
    out = []
    for line in path.read_text().splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            out.append([c.strip() for c in line.split(",")])
    return out


def _pose(vals: list[str]) -> Pose:
    q = [float(v) for v in vals[:4]]
    t = np.array([float(v) for v in vals[4:7]])
    return Pose(matrix_from_quat(q), t)


def _to_y_up(p: Pose) -> Pose:
    # x_cam = R x + t with x = Y_UP x' (Y_UP is its own inverse).
    return Pose(p.R @ Y_UP, p.t)


def _sensors(path: Path) -> dict[str, tuple[str, int, int, list[float]]]:
    return {r[0]: (r[3], int(r[4]), int(r[5]), [float(v) for v in r[6:]]) for r in _rows(path)}


def mapping_views(root: str | Path) -> list[KaptureView]:
    root = Path(root)
    sensors = _sensors(root / "mapping/sensors/sensors.txt")
    rigs = {r[1]: _pose(r[2:]) for r in _rows(root / "mapping/sensors/rigs.txt")}
    traj = {r[0]: _pose(r[2:]) for r in _rows(root / "mapping/sensors/trajectories.txt")}
    views = []
    for ts, sensor, rel in _rows(root / "mapping/sensors/records_camera.txt"):
        rig_from_world = traj[ts]
        cam_from_rig = rigs[sensor]
        R = cam_from_rig.R @ rig_from_world.R
        t = cam_from_rig.R @ rig_from_world.t + cam_from_rig.t
        name = rel.split("/frames/rgb/", 1)[1]
        views.append(
            KaptureView(name, root / MAPPING_ROOT / name, _to_y_up(Pose(R, t)), sensors[sensor])
        )
    return sorted(views, key=lambda v: v.name)


def query_views(root: str | Path) -> list[KaptureView]:
    root = Path(root)
    sensors = _sensors(root / "query/sensors/sensors.txt")
    traj = {r[1]: _pose(r[2:]) for r in _rows(root / "query/sensors/trajectories.txt")}
    views = []
    for _ts, sensor, rel in _rows(root / "query/sensors/records_camera.txt"):
        name = rel.split("/frames/rgb/", 1)[1]
        views.append(
            KaptureView(name, root / QUERY_ROOT / name, _to_y_up(traj[sensor]), sensors[sensor])
        )
    return views
