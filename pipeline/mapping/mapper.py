"""Reconstruction from the database: COLMAP's incremental mapper (global as an option).

The mapper is one process using all the driver's threads (COLMAP parallelises bundle
adjustment itself); Ray has nothing to add inside one reconstruction.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path


class MapperKind(StrEnum):
    INCREMENTAL = "incremental"
    GLOBAL = "global"


@dataclass(frozen=True)
class MapperOptions:
    kind: MapperKind = MapperKind.INCREMENTAL
    num_threads: int = -1  # all cores of the driver
    seed: int = 0
    # Small fragments are still worth keeping: merging can join them to the main model.
    min_model_size: int = 3
    # COLMAP's defaults: fewer inliers (tried: 20) let repeated shelves register photos in
    # the wrong place.
    abs_pose_min_num_inliers: int = 30
    init_min_num_inliers: int = 100
    # Global bundle adjustment runs each time the model has grown by this factor (frames
    # and points; COLMAP's default is 1.1) and leaves out points whose frames other points
    # already constrain (COLMAP's ba_global_ignore_redundant_points3D, off by default): on
    # full-1's first 300 photos mapping took 76 s against 127 s, every photo registered,
    # the same points (48.8k) and camera error (bench_mapping.py --parts speed).
    ba_global_ratio: float = 1.3
    ba_global_ignore_redundant_points: bool = True
    # Each global bundle adjustment is repeated (after retriangulation) until the model
    # changes less than COLMAP's threshold, at most this many times (COLMAP's default).
    ba_global_max_refinements: int = 5


def _incremental_options(o: MapperOptions, image_names: Sequence[str] | None = None):
    import pycolmap

    p = pycolmap.IncrementalPipelineOptions()
    p.num_threads = o.num_threads
    p.random_seed = o.seed
    p.min_model_size = o.min_model_size
    p.mapper.abs_pose_min_num_inliers = o.abs_pose_min_num_inliers
    p.mapper.init_min_num_inliers = o.init_min_num_inliers
    p.ba_global_frames_ratio = o.ba_global_ratio
    p.ba_global_points_ratio = o.ba_global_ratio
    p.mapper.ba_global_ignore_redundant_points3D = o.ba_global_ignore_redundant_points
    p.ba_global_max_refinements = o.ba_global_max_refinements
    p.extract_colors = True
    if image_names:
        p.image_names = list(image_names)
    return p


def run_mapper(
    database_path: str | os.PathLike,
    image_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    options: MapperOptions,
    input_model: str | os.PathLike | None = None,
) -> list:
    """Reconstruct; returns the models (pycolmap.Reconstruction), largest first.
    With `input_model` the incremental mapper continues that model, registering the
    database's photos it does not hold yet (used by merging and growing)."""
    import pycolmap

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if options.kind == MapperKind.GLOBAL and input_model is None:
        g = pycolmap.GlobalPipelineOptions()
        g.num_threads = options.num_threads
        g.random_seed = options.seed
        recs = pycolmap.global_mapping(os.fspath(database_path), os.fspath(image_dir), out, g)
    else:
        recs = pycolmap.incremental_mapping(
            os.fspath(database_path),
            os.fspath(image_dir),
            out,
            _incremental_options(options),
            input_path=os.fspath(input_model) if input_model else "",
        )
    models = [r for r in recs.values() if r.num_reg_images() > 0]
    models.sort(key=lambda r: r.num_reg_images(), reverse=True)
    return models


def registered_names(rec) -> set[str]:
    return {rec.image(i).name for i in rec.reg_image_ids()}
