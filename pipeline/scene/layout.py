"""The rendered building: a library-like room made of axis-aligned boxes.

Every surface is a face of a box; the room's walls, floor and ceiling are boxes just outside
the room, so every face that can be seen points into the room. The plan layout is fixed per
size (so route cases and tests can rely on it); the seed changes every texture, the lights'
jitter and the photographer's walk.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from shapely.geometry import Polygon, box
from shapely.ops import unary_union

FACES = ("px", "nx", "py", "ny", "pz", "nz")
NORMALS = {
    "px": (1, 0, 0),
    "nx": (-1, 0, 0),
    "py": (0, 1, 0),
    "ny": (0, -1, 0),
    "pz": (0, 0, 1),
    "nz": (0, 0, -1),
}
# Kinds whose footprint blocks walking.
OBSTACLE_KINDS = ("shelf", "table", "chair", "cabinet", "pillar", "desk")


@dataclass(frozen=True)
class Box:
    label: str
    kind: str
    min: tuple[float, float, float]
    max: tuple[float, float, float]
    # Material of each face by name (see render.MATERIALS); faces not listed use `default`.
    faces: dict[str, str] = field(default_factory=dict)
    default: str = "plain"
    obstacle: bool = False

    @property
    def footprint(self) -> Polygon:
        return box(self.min[0], self.min[2], self.max[0], self.max[2])

    def moved(self, dx: float, dz: float) -> Box:
        return replace(
            self,
            min=(self.min[0] + dx, self.min[1], self.min[2] + dz),
            max=(self.max[0] + dx, self.max[1], self.max[2] + dz),
        )

    def to_json(self) -> dict:
        return {
            "label": self.label,
            "kind": self.kind,
            "min": list(self.min),
            "max": list(self.max),
        }


@dataclass(frozen=True)
class Scene:
    name: str
    width: float  # x extent
    depth: float  # z extent
    height: float
    boxes: tuple[Box, ...]
    lights: tuple[tuple[float, float, float], ...]  # ceiling lamps (x, y, z)
    # Stretches of wall kept free of posters: (wall label, start_m, end_m) along the wall.
    blank_spans: tuple[tuple[str, float, float], ...] = ()
    # The object moved for the `moved` query variant and by how much (dx, dz).
    movable: tuple[str, float, float] | None = None

    @property
    def room(self) -> Polygon:
        return box(0, 0, self.width, self.depth)

    @property
    def obstacles(self) -> list[Box]:
        return [b for b in self.boxes if b.obstacle]

    def walkable(self) -> Polygon:
        return self.room.difference(unary_union([b.footprint for b in self.obstacles]))

    def with_moved_object(self) -> Scene:
        label, dx, dz = self.movable
        return replace(
            self,
            boxes=tuple(b.moved(dx, dz) if b.label.startswith(label) else b for b in self.boxes),
        )


def _room_shell(W: float, D: float, H: float) -> list[Box]:
    t = 0.2
    return [
        Box("wall_south", "wall", (-t, 0, -t), (W + t, H, 0), {"pz": "wall"}),
        Box("wall_north", "wall", (-t, 0, D), (W + t, H, D + t), {"nz": "wall"}),
        Box("wall_west", "wall", (-t, 0, 0), (0, H, D), {"px": "wall"}),
        Box("wall_east", "wall", (W, 0, 0), (W + t, H, D), {"nx": "wall"}),
        Box("floor", "floor", (-t, -0.1, -t), (W + t, 0, D + t), {"py": "floor"}),
        Box("ceiling", "ceiling", (-t, H, -t), (W + t, H + 0.1, D + t), {"ny": "ceiling"}),
    ]


def _shelf_row(label: str, x0: float, z0: float, x1: float, z1: float, h: float) -> Box:
    """A free-standing double-sided bookcase: books on both long faces."""
    long_x = (x1 - x0) > (z1 - z0)
    faces = {"pz": "books", "nz": "books"} if long_x else {"px": "books", "nx": "books"}
    return Box(label, "shelf", (x0, 0, z0), (x1, h, z1), faces, default="shelf_end", obstacle=True)


def _wall_case(label: str, x0, z0, x1, z1, h: float, front: str) -> Box:
    return Box(
        label,
        "shelf",
        (x0, 0, z0),
        (x1, h, z1),
        {front: "books", "py": "wood"},
        default="wood",
        obstacle=True,
    )


def _table(label: str, cx: float, cz: float, sx: float, sz: float, h: float = 0.75) -> list[Box]:
    top = Box(
        label,
        "table",
        (cx - sx / 2, h - 0.04, cz - sz / 2),
        (cx + sx / 2, h, cz + sz / 2),
        default="wood",
        obstacle=True,
    )
    legs = []
    for i, (ex, ez) in enumerate(((-1, -1), (-1, 1), (1, -1), (1, 1))):
        lx, lz = cx + ex * (sx / 2 - 0.06), cz + ez * (sz / 2 - 0.06)
        legs.append(
            Box(
                f"{label}_leg{i}",
                "table_leg",
                (lx - 0.03, 0, lz - 0.03),
                (lx + 0.03, h - 0.04, lz + 0.03),
                default="metal",
            )
        )
    return [top, *legs]


def _chair(label: str, cx: float, cz: float, facing: str) -> list[Box]:
    s = 0.22
    seat = Box(
        label, "chair", (cx - s, 0, cz - s), (cx + s, 0.46, cz + s), default="fabric", obstacle=True
    )
    # The backrest stands on the side away from the table the chair faces.
    off = {"pz": (0, -1), "nz": (0, 1), "px": (-1, 0), "nx": (1, 0)}[facing]
    bx, bz = cx + off[0] * (s - 0.03), cz + off[1] * (s - 0.03)
    hx, hz = (s, 0.03) if off[0] == 0 else (0.03, s)
    back = Box(
        f"{label}_back",
        "chair_back",
        (bx - hx, 0.46, bz - hz),
        (bx + hx, 0.92, bz + hz),
        default="fabric",
    )
    return [seat, back]


def _pillar(label: str, cx: float, cz: float, H: float, s: float = 0.5) -> Box:
    return Box(
        label,
        "pillar",
        (cx - s / 2, 0, cz - s / 2),
        (cx + s / 2, H, cz + s / 2),
        default="concrete",
        obstacle=True,
    )


def _cabinet(label: str, x0, z0, x1, z1, h: float, front: str) -> Box:
    return Box(
        label,
        "cabinet",
        (x0, 0, z0),
        (x1, h, z1),
        {front: "cabinet"},
        default="painted",
        obstacle=True,
    )


def _desk(label: str, x0, z0, x1, z1) -> Box:
    """A help desk with drawers on both long sides."""
    faces = {"nx": "cabinet", "px": "cabinet"}
    return Box(label, "desk", (x0, 0, z0), (x1, 1.0, z1), faces, default="wood", obstacle=True)


def _lamps(W: float, D: float, H: float, spacing: float) -> tuple[tuple[float, float, float], ...]:
    nx, nz = max(1, round(W / spacing)), max(1, round(D / spacing))
    return tuple(
        ((i + 0.5) * W / nx, H - 0.02, (j + 0.5) * D / nz) for i in range(nx) for j in range(nz)
    )


def library(size: str) -> Scene:
    """The mapped building. `full`: about 25 m x 13 m x 3 m; `small`: 12 m x 8 m x 3 m."""
    if size == "full":
        W, D, H = 25.0, 13.0, 3.0
        boxes = _room_shell(W, D, H)
        for i in range(4):
            x0 = 7.0 + i * 2.2
            boxes.append(_shelf_row(f"shelf_{i + 1}", x0, 4.0, x0 + 0.5, 9.0, 2.0))
        boxes.append(_wall_case("wallcase_north", 3.0, 12.6, 10.0, 13.0, 2.2, "nz"))
        boxes.append(_wall_case("wallcase_west", 0.0, 3.5, 0.4, 9.5, 2.2, "px"))
        for k, (cx, cz) in enumerate(((19.5, 4.6), (22.0, 4.6), (19.5, 8.4), (22.0, 8.4))):
            boxes += _table(f"table_{k + 1}", cx, cz, 1.6, 0.9)
            boxes += _chair(f"chair_{k + 1}a", cx - 0.35, cz - 0.72, "pz")
            boxes += _chair(f"chair_{k + 1}b", cx + 0.35, cz + 0.72, "nz")
        for k, (cx, cz) in enumerate(((4.8, 3.0), (4.8, 10.0), (16.6, 3.0), (16.6, 10.0))):
            boxes.append(_pillar(f"pillar_{k + 1}", cx, cz, H))
        boxes.append(_cabinet("cabinet_1", 8.0, 0.0, 11.0, 0.5, 1.0, "pz"))
        boxes.append(_cabinet("cabinet_2", 13.0, 0.0, 15.0, 0.5, 1.3, "pz"))
        boxes.append(_cabinet("cabinet_3", 18.5, 12.5, 22.5, 13.0, 1.1, "nz"))
        boxes.append(_desk("desk", 2.6, 5.6, 3.8, 7.6))
        return Scene(
            "library-full",
            W,
            D,
            H,
            tuple(boxes),
            _lamps(W, D, H, 4.0),
            blank_spans=(("wall_east", 5.8, 7.2), ("wall_south", 3.2, 4.6)),
            movable=("chair_1a", -0.6, -0.35),
        )
    if size == "small":
        W, D, H = 12.0, 8.0, 3.0
        boxes = _room_shell(W, D, H)
        boxes.append(_shelf_row("shelf_1", 4.5, 2.6, 5.0, 5.4, 2.0))
        boxes.append(_shelf_row("shelf_2", 6.7, 2.6, 7.2, 5.4, 2.0))
        boxes.append(_wall_case("wallcase_north", 2.0, 7.6, 7.0, 8.0, 2.2, "nz"))
        boxes += _table("table_1", 9.3, 3.4, 1.4, 0.8)
        boxes += _chair("chair_1a", 9.0, 2.75, "pz")
        boxes += _chair("chair_1b", 9.6, 4.05, "nz")
        boxes.append(_pillar("pillar_1", 9.3, 5.6, H))
        boxes.append(_cabinet("cabinet_1", 6.0, 0.0, 8.0, 0.45, 1.1, "pz"))
        boxes.append(_desk("desk", 2.2, 3.4, 3.0, 4.8))
        return Scene(
            "library-small",
            W,
            D,
            H,
            tuple(boxes),
            _lamps(W, D, H, 3.5),
            blank_spans=(("wall_east", 3.4, 4.8), ("wall_south", 4.4, 5.8)),
            movable=("chair_1a", -0.5, -0.3),
        )
    raise ValueError(f"unknown scene size {size!r} (small or full)")


def annex() -> Scene:
    """A room that is never mapped: the source of the `outside` negative queries."""
    W, D, H = 9.0, 7.0, 2.8
    boxes = _room_shell(W, D, H)
    boxes.append(_shelf_row("shelf_1", 3.0, 2.5, 6.0, 3.0, 1.8))
    boxes.append(_cabinet("cabinet_1", 0.0, 5.0, 0.5, 6.8, 1.2, "px"))
    boxes += _table("table_1", 6.5, 5.2, 1.2, 0.8)
    return Scene("annex", W, D, H, tuple(boxes), _lamps(W, D, H, 3.0))


def face_frame(b: Box, face: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """(origin, u, v, width_m, height_m) of a face: texture column = (p-origin).u * ppm,
    row = (p-origin).v * ppm. Vertical faces have v pointing down and u to the right as seen
    from outside; horizontal faces have u = +x and v = +z."""
    lo, hi = np.array(b.min, float), np.array(b.max, float)
    n = np.array(NORMALS[face], float)
    if face in ("py", "ny"):
        y = hi[1] if face == "py" else lo[1]
        origin = np.array([lo[0], y, lo[2]])
        return origin, np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), hi[0] - lo[0], hi[2] - lo[2]
    v = np.array([0, -1.0, 0])
    u = np.cross(np.array([0, 1.0, 0]), n)
    # The face's plane coordinate along its normal, then the corner with the smallest u.
    axis = int(np.argmax(np.abs(n)))
    corner = np.where(u < 0, hi, lo)
    corner[axis] = hi[axis] if n[axis] > 0 else lo[axis]
    corner[1] = hi[1]
    width = float(np.abs(u) @ (hi - lo))
    return corner, u, v, width, hi[1] - lo[1]


def free_of_obstacles(scene: Scene, x: float, z: float, clearance: float) -> bool:
    from shapely.geometry import Point

    p = Point(x, z)
    if not scene.room.buffer(-clearance).contains(p):
        return False
    return all(b.footprint.distance(p) >= clearance for b in scene.obstacles)


def angle_wrap(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


__all__ = ["Box", "Scene", "library", "annex", "face_frame", "free_of_obstacles", "angle_wrap"]
