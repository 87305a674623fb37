"""Named destinations stored with the map (`nav/pois.json`).

`[{"id": "reading-area", "name": "Reading area", "position": [x, y, z]}, ...]`, world frame.
The operator adds more through the service (GET/POST pois); for the rendered scenes a few
are derived from the ground truth so that tests and demos have destinations by name.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import shapely

POI_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


class PoiError(ValueError):
    """A POI with a bad id, name or position."""


def check_poi(p: dict) -> dict:
    pid = p.get("id")
    if not isinstance(pid, str) or not POI_ID.match(pid):
        raise PoiError(f"POI id {pid!r}: letters, digits, '_', '.', '-' only, at most 64")
    pos = p.get("position")
    if not (isinstance(pos, list | tuple) and len(pos) == 3 and all(np.isfinite(pos))):
        raise PoiError(f"POI {pid!r}: position must be [x, y, z]")
    return {"id": pid, "name": str(p.get("name") or pid), "position": [float(v) for v in pos]}


def load_pois(path: str | Path) -> list[dict]:
    path = Path(path)
    if not path.is_file():
        return []
    return [check_poi(p) for p in json.loads(path.read_text())]


def save_pois(pois: list[dict], path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps([check_poi(p) for p in pois], indent=1))
    return path


# Scene objects (by label prefix) that make useful destinations, with a display name.
_SCENE_POIS = (
    ("desk", "help-desk", "Help desk"),
    ("table_1", "reading-area", "Reading area"),
    ("shelf_1", "bookcase-1", "Bookcase 1"),
    ("wallcase_north", "north-wall-books", "Books on the north wall"),
    ("cabinet_1", "cabinets", "Cabinets"),
    ("pillar_1", "pillar-1", "Pillar 1"),
)


def scene_pois(
    boxes: list[dict], walkable, first_camera_xz=None, clearance_m: float = 0.5
) -> list[dict]:
    """A few POIs of a rendered scene: each beside a known object, at the free point nearest
    its centre with `clearance_m` from every obstacle; plus `entrance` where the
    photographer started, when given."""
    free = walkable.buffer(-clearance_m)
    out = []
    by_label = {b["label"]: b for b in boxes}
    for label, pid, name in _SCENE_POIS:
        b = by_label.get(label)
        if b is None or free.is_empty:
            continue
        c = shapely.Point((b["min"][0] + b["max"][0]) / 2, (b["min"][2] + b["max"][2]) / 2)
        q = shapely.shortest_line(c, free).coords[1]
        out.append({"id": pid, "name": name, "position": [round(q[0], 3), 0.0, round(q[1], 3)]})
    if first_camera_xz is not None and not free.is_empty:
        p = shapely.Point(first_camera_xz)
        q = p.coords[0] if free.contains(p) else shapely.shortest_line(p, free).coords[1]
        out.append(
            {
                "id": "entrance",
                "name": "Entrance",
                "position": [round(q[0], 3), 0.0, round(q[1], 3)],
            }
        )
    return out
