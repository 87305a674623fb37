"""Refresh: photos of an area that changed, added to the map as grow adds them, and what
they contradict taken out (pipeline/mapping/change.py): old 3D points the new cameras look
straight at and never observe, and old photos whose points are mostly such. The result is
a new bundle whose report.json says what was retired and why (`change`); its floor plan
and navigation mesh are then built from what is left, as after any build."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from pipeline.mapping.assemble import BuildSummary, ProgressFn
from pipeline.mapping.build import PhotoArg
from pipeline.mapping.change import ChangeOptions, find_contradicted, retire
from pipeline.mapping.grow import GrowOptions, grow_map


@dataclass(frozen=True)
class RefreshOptions:
    grow: GrowOptions = field(default_factory=GrowOptions)
    change: ChangeOptions = field(default_factory=ChangeOptions)


def refresh_map(
    bundle_dir: str | os.PathLike,
    photos: str | os.PathLike | Sequence[PhotoArg],
    out_dir: str | os.PathLike,
    gcp: str | os.PathLike | None = None,
    options: RefreshOptions | None = None,
    progress: ProgressFn | None = None,
) -> BuildSummary:
    """Write in `out_dir` the map of `bundle_dir` refreshed with the new photos (as
    grow_map takes them); `bundle_dir` is only read. GrowError when they do not connect."""
    options = options or RefreshOptions()

    def detect(rec: Any, new_names: set[str]) -> tuple[dict[str, str], dict]:
        report = find_contradicted(rec, new_names, options.change)
        retire(rec, report)
        return report.photos_retired, report.to_json()

    return grow_map(bundle_dir, photos, out_dir, gcp, options.grow, progress, retire=detect)
