"""Merge two maps built apart (two wings, two contributors) into one.

The second map's photos are grown into the first map (grow.py): matched against the
first map's photos its retrieval ranks alike, registered by the incremental mapper in the
first map's frame, and the second map's GCPs added to the first's, so that the result is
metric when either was. The models are not aligned point to point: two maps built apart
share no photo, and a similarity fitted on matched 3D points of two noisy models is what
registering the photos again does, with a bundle adjustment after it.

Names: a photo of the second map whose name the first already uses joins as
`<prefix><name>` (its GCP row too); the result says which were renamed.

Refused (MergeError, nothing written):
- the maps share no overlap: no photo of the second map matches one of the first (grow's
  GrowError, whose reason is kept);
- the overlap is too thin to carry the second map: fewer than `min_joined` of its
  registered photos end in the merged model, so a merge would drop most of it.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from pipeline import mapbundle
from pipeline.mapping.build import BuildError, ProgressFn
from pipeline.mapping.features import Photo
from pipeline.mapping.georef import camera_centres, read_gcp_csv
from pipeline.mapping.grow import GrowError, GrowOptions, grow_map


class MergeError(BuildError):
    """The two maps cannot be merged: the reason says why."""


@dataclass(frozen=True)
class MergeOptions:
    grow: GrowOptions = field(default_factory=GrowOptions)
    # Share of the second map's registered photos that must end in the merged model. A
    # map's photos are connected among themselves, so once the overlap registers the rest
    # follow; far fewer means the two only touch at a few photos and the merge would leave
    # the rest of the second map out.
    min_joined: float = 0.9
    rename_prefix: str = "b-"


@dataclass(frozen=True)
class RenamedPhoto:
    """A photo under another name (it must pickle: Ray tasks read it)."""

    name: str
    photo: Photo

    def read_bytes(self) -> bytes:
        return self.photo.read_bytes()

    def __str__(self) -> str:
        return os.fspath(self.photo) if isinstance(self.photo, os.PathLike) else str(self.photo)


@dataclass
class MergeReport:
    photos_a: int  # photos of the first map (all of its bundle's)
    photos_b: int  # photos of the second map given
    registered_b: int  # of those, registered in the second map
    joined_b: int  # of those, registered in the merged model
    renamed: dict[str, str]  # second map's name -> name in the merged map
    gcps_a: int
    gcps_b: int

    def to_json(self) -> dict:
        return {
            "photos_a": self.photos_a,
            "photos_b": self.photos_b,
            "registered_b": self.registered_b,
            "joined_b": self.joined_b,
            "joined_share": round(self.joined_b / max(1, self.registered_b), 4),
            "renamed": self.renamed,
            "gcps_a": self.gcps_a,
            "gcps_b": self.gcps_b,
        }


def merged_names(names_a: Sequence[str], names_b: Sequence[str], prefix: str) -> dict[str, str]:
    """The second map's names the first already uses, each with its name in the merged
    map: `prefix` + name (then prefix + k + "-" + name) until it is free."""
    in_a = set(names_a)
    taken = in_a | set(names_b)
    renamed: dict[str, str] = {}
    for name in names_b:
        if name not in in_a:
            continue
        k, new = 1, prefix + name
        while new in taken:
            k += 1
            new = f"{prefix}{k}-{name}"
        renamed[name] = new
        taken.add(new)
    return renamed


def merge_maps(
    bundle_a: str | os.PathLike,
    bundle_b: str | os.PathLike,
    photos_b: Sequence[Photo],
    out_dir: str | os.PathLike,
    options: MergeOptions | None = None,
    progress: ProgressFn | None = None,
):
    """Write the merged bundle in `out_dir`: map `bundle_a` with the photos of map
    `bundle_b` (`photos_b`, named as in that map; the photos it retired left out by the
    caller). Both bundles are only read. Returns (BuildSummary, MergeReport); raises
    MergeError when the maps do not overlap enough."""
    options = options or MergeOptions()
    a, b = mapbundle.load(bundle_a), mapbundle.load(bundle_b)
    renamed = merged_names([p["name"] for p in a.photos], [ph.name for ph in photos_b],
                           options.rename_prefix)  # fmt: skip
    items = [RenamedPhoto(renamed[ph.name], ph) if ph.name in renamed else ph for ph in photos_b]
    if not items:
        raise MergeError("the second map has no photos to merge")
    out = Path(out_dir)
    gcp = None
    gcps_b = read_gcp_csv(b.gcp_path) if b.gcp_path else []
    if gcps_b:
        out.parent.mkdir(parents=True, exist_ok=True)
        gcp = out.parent / f".{out.name}-gcp-b.csv"
        rows = ["image,x,y,z"] + [
            f"{renamed.get(g.name, g.name)},{g.xyz[0]!r},{g.xyz[1]!r},{g.xyz[2]!r}" for g in gcps_b
        ]
        gcp.write_text("\n".join(rows) + "\n")
    registered_b = {renamed.get(n, n) for n in camera_centres(b.reconstruction())}
    try:
        summary = grow_map(bundle_a, items, out, gcp=gcp, options=options.grow, progress=progress,
                           kind="merge")  # fmt: skip
    except GrowError as exc:
        raise MergeError(f"the maps share no overlap: {exc}") from None
    finally:
        if gcp is not None:
            gcp.unlink(missing_ok=True)
    joined = registered_b & set(camera_centres(mapbundle.load(out).reconstruction()))
    report = MergeReport(
        photos_a=len(a.photos),
        photos_b=len(items),
        registered_b=len(registered_b),
        joined_b=len(joined),
        renamed=renamed,
        gcps_a=len(read_gcp_csv(a.gcp_path)) if a.gcp_path else 0,
        gcps_b=len(gcps_b),
    )
    if len(joined) < options.min_joined * len(registered_b):
        shutil.rmtree(out, ignore_errors=True)
        raise MergeError(
            f"too little overlap: only {len(joined)} of the second map's {len(registered_b)} "
            f"registered photos joined the first map (at least {options.min_joined:.0%} must); "
            "photograph the area where the two maps meet and merge again"
        )
    # The bundle says what it was merged from (report.json, beside grow's own report).
    path = out / mapbundle.REPORT
    rep = json.loads(path.read_text()) if path.is_file() else {}
    rep["merge_maps"] = report.to_json()
    path.write_text(json.dumps(rep, indent=1))
    return summary, report
