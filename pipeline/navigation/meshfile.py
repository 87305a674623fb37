"""The navigation mesh artefact: the hand-off between the build and the query side.

One `.npz` file with a format name and version that `load_navmesh` checks, so a service
never runs on a mesh written by an incompatible build. Units: metres, plan coordinates
(x, z) of the world frame.

Arrays:
- `vertices` (V, 2) float64; `triangles` (T, 3) int32, counter-clockwise;
- `neighbors` (T, 3) int32: the triangle across the edge opposite corner k, -1 at a wall;
- `free_wkb`: the walkable area shrunk by the agent radius (WKB), for snapping;
- `grid_*`: a uniform grid over the mesh, cell -> triangles whose box overlaps it (CSR),
  for point location in O(1);
- `vg_*`: the exact visibility graph of the shrunk area: its reflex corners (`vg_nodes`,
  with the ring neighbours `vg_prev`/`vg_next` for the tangent test), the all-pairs
  shortest distances between them (`vg_dist`, inf across disconnected parts) and the
  predecessor matrix (`vg_pred`) to read the paths back.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from shapely.geometry import MultiPolygon, Polygon, shape
from shapely.ops import unary_union

# The navigation artefacts inside a map bundle (paths relative to the bundle root).
NAV_DIR = "nav"
FLOORPLAN = "nav/floorplan.geojson"
OBSTACLES_OBJ = "nav/obstacles.obj"
NAVMESH = "nav/navmesh.npz"
VIEWS = "nav/views.npz"
POIS = "nav/pois.json"
NAV_REPORT = "nav/report.json"
# A map of several floors (docs/navigation.md, "Floors"): its levels, each with its mesh,
# and the connectors between them. A one-floor map has no such file.
LEVELS = "nav/levels.json"
LEVELS_SCHEMA = "indoornav-levels/1"


def level_navmesh(level: int) -> str:
    """The mesh of one level: level 0's where a one-floor map has its only one."""
    return NAVMESH if level == 0 else f"nav/navmesh_level{level}.npz"


NAVMESH_FORMAT = "indoornav-navmesh"
NAVMESH_VERSION = 1


class NavMeshFormatError(ValueError):
    """The file is not a navigation mesh of a version this code reads."""


@dataclass
class NavMesh:
    vertices: np.ndarray
    triangles: np.ndarray
    neighbors: np.ndarray
    agent_radius_m: float
    free_wkb: bytes
    grid_origin: np.ndarray
    grid_cell_m: float
    grid_shape: tuple[int, int]
    grid_indptr: np.ndarray
    grid_indices: np.ndarray
    vg_nodes: np.ndarray
    vg_prev: np.ndarray
    vg_next: np.ndarray
    vg_dist: np.ndarray
    vg_pred: np.ndarray
    meta: dict = field(default_factory=dict)

    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        np.savez_compressed(
            buf,
            format=np.array(NAVMESH_FORMAT),
            version=np.array(NAVMESH_VERSION),
            vertices=self.vertices,
            triangles=self.triangles.astype(np.int32),
            neighbors=self.neighbors.astype(np.int32),
            agent_radius_m=np.array(self.agent_radius_m),
            free_wkb=np.frombuffer(self.free_wkb, dtype=np.uint8),
            grid_origin=self.grid_origin,
            grid_cell_m=np.array(self.grid_cell_m),
            grid_shape=np.array(self.grid_shape),
            grid_indptr=self.grid_indptr.astype(np.int32),
            grid_indices=self.grid_indices.astype(np.int32),
            vg_nodes=self.vg_nodes,
            vg_prev=self.vg_prev,
            vg_next=self.vg_next,
            vg_dist=self.vg_dist,
            vg_pred=self.vg_pred.astype(np.int32),
            meta=np.array(json.dumps(self.meta)),
        )
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> NavMesh:
        try:
            z = np.load(io.BytesIO(data), allow_pickle=False)
            fmt, ver = str(z["format"]), int(z["version"])
        except (OSError, ValueError, KeyError) as exc:
            raise NavMeshFormatError(f"not a navigation mesh file: {exc}") from None
        if fmt != NAVMESH_FORMAT:
            raise NavMeshFormatError(f"format {fmt!r}, expected {NAVMESH_FORMAT!r}")
        if ver != NAVMESH_VERSION:
            raise NavMeshFormatError(
                f"navigation mesh version {ver}, this code reads {NAVMESH_VERSION}: rebuild it"
            )
        missing = {"vertices", "triangles", "neighbors", "free_wkb", "vg_dist"} - set(z.files)
        if missing:
            raise NavMeshFormatError(f"navigation mesh file lacks {sorted(missing)}")
        return cls(
            vertices=z["vertices"].astype(float),
            triangles=z["triangles"].astype(np.int64),
            neighbors=z["neighbors"].astype(np.int64),
            agent_radius_m=float(z["agent_radius_m"]),
            free_wkb=z["free_wkb"].tobytes(),
            grid_origin=z["grid_origin"].astype(float),
            grid_cell_m=float(z["grid_cell_m"]),
            grid_shape=tuple(int(v) for v in z["grid_shape"]),
            grid_indptr=z["grid_indptr"].astype(np.int64),
            grid_indices=z["grid_indices"].astype(np.int64),
            vg_nodes=z["vg_nodes"].astype(float),
            vg_prev=z["vg_prev"].astype(float),
            vg_next=z["vg_next"].astype(float),
            vg_dist=z["vg_dist"].astype(float),
            vg_pred=z["vg_pred"].astype(np.int64),
            meta=json.loads(str(z["meta"])),
        )


def load_floorplan_geojson(
    data: dict | str | Path,
) -> tuple[Polygon, list[tuple[Polygon, float]], Polygon | MultiPolygon]:
    """(boundary, [(obstacle, height_m)], walkable) from a floor-plan GeoJSON (ours or the
    scene generator's ground truth: both use `properties.kind`). The never-seen area
    (`unknown`) is read by `load_unknown`; other kinds are ignored."""
    if not isinstance(data, dict):
        data = json.loads(Path(data).read_text())
    boundary, walkable, obstacles = None, None, []
    for f in data["features"]:
        kind = f["properties"].get("kind")
        geom = shape(f["geometry"])
        if kind == "boundary":
            boundary = geom
        elif kind == "walkable":
            walkable = geom
        elif kind == "obstacle":
            obstacles.append((geom, float(f["properties"].get("height_m", 0.0))))
    if boundary is None or walkable is None:
        raise NavMeshFormatError("floor plan GeoJSON needs a boundary and a walkable feature")
    return boundary, obstacles, walkable


def load_unknown(data: dict | str | Path) -> Polygon | MultiPolygon:
    """The part of the room no camera ever saw (`properties.kind == "unknown"`), from a
    floor-plan GeoJSON; an empty Polygon when the plan has none (plans written before the
    kind existed, or a room seen everywhere). It is not walkable: the walkable feature
    already excludes it, so it only matters for drawing the plan."""
    if not isinstance(data, dict):
        data = json.loads(Path(data).read_text())
    parts = []
    for f in data.get("features", []):
        if (f.get("properties") or {}).get("kind") != "unknown" or not f.get("geometry"):
            continue
        geom = shape(f["geometry"])
        parts.extend(g for g in getattr(geom, "geoms", [geom]) if g.geom_type == "Polygon")
    parts = [g for g in parts if not g.is_empty]
    if len(parts) <= 1:
        return parts[0] if parts else Polygon()
    return unary_union(parts)  # one valid area, even from several overlapping features


def save_navmesh(mesh: NavMesh, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    tmp.write_bytes(mesh.to_bytes())
    tmp.replace(path)
    return path


def load_navmesh(path: str | Path) -> NavMesh:
    return NavMesh.from_bytes(Path(path).read_bytes())


def navmesh_obj(mesh: NavMesh, floors: list[tuple[int, float, NavMesh]] | None = None) -> str:
    """The mesh as Wavefront OBJ in world coordinates (y = 0), for export and viewers; a
    map of several floors gives `floors` ((level, floor height, mesh) each), one object
    `level_k` per floor at its height."""
    lines = [f"# indoornav navigation mesh, agent radius {mesh.agent_radius_m} m"]
    base = 1
    for level, y, m in floors or [(0, 0.0, mesh)]:
        if floors:
            lines.append(f"o level_{level}")
        lines += [f"v {x:.4f} {y:.4g} {z:.4f}" for x, z in m.vertices]
        # OBJ faces counter-clockwise seen from +Y: plan (x, z) CCW is clockwise from above.
        lines += [f"f {a + base} {c + base} {b + base}" for a, b, c in m.triangles]
        base += len(m.vertices)
    return "\n".join(lines) + "\n"
