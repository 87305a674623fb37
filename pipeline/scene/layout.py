"""The rendered building: a library-like room made of axis-aligned boxes.

Every surface is a face of a box; the room's walls, floor and ceiling are boxes just outside
the room, so every face that can be seen points into the room. The plan layout of
`small` and `full` is fixed (so route cases and tests can rely on it); the seed changes every
texture, the lights' jitter and the photographer's walk. `varied` draws the layout itself
from the seed (`varied()`): room size and aspect, shelves long and short, tables with chairs
in the open and against walls, islands of low cabinets, benches, pillars, dense or sparse,
a darker or lighter floor; so that a floor-plan rule can be judged on rooms it was not
tuned on.
"""

from __future__ import annotations

import math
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
OBSTACLE_KINDS = ("shelf", "table", "chair", "cabinet", "pillar", "desk", "bench")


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
    # Another look for the same box (0: the usual one): its textures are drawn again, as
    # when a wall's posters are replaced (pipeline/scene/change.py).
    variant: int = 0
    # The storey the box stands on (`Scene.levels`; 0 in a one-floor scene). Its footprint
    # blocks walking on that floor only.
    level: int = 0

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
    # Floor tile colour (RGB); the default is the pale, low-contrast floor of small/full.
    floor_rgb: tuple[int, int, int] = (172, 165, 152)
    # The photographer's aisles (`varied`): x of each aisle walked from z = aisle_z[0] to
    # aisle_z[1] and back, with transits along aisle_z[0] between them.
    aisles: tuple[float, ...] = ()
    aisle_z: tuple[float, float] = (0.0, 0.0)
    # A building of several storeys (`building`): the height of each floor (level 0 the
    # lowest), the stairs and lifts joining them (dicts: kind "stairs"|"lift", level_a,
    # level_b, foot_a and foot_b (plan [x, z] where the walk leaves floor a / arrives on
    # floor b; also as levels [a, b] and feet [foot_a, foot_b]), length_m (foot_a to
    # foot_b along the walking surface: for stairs the approaches and the pitch line,
    # for a lift its vertical ride), footprint [x0, z0, x1, z1], plus for stairs risers,
    # rise_m, going_m, slope_m, bottom/top [x, y, z], axis "+z"), and the holes in a floor
    # over a stairwell (level, (x0, z0, x1, z1)): not walkable on that level, no box there.
    levels: tuple[float, ...] = (0.0,)
    connectors: tuple[dict, ...] = ()
    openings: tuple[tuple[int, tuple[float, float, float, float]], ...] = ()
    # Clear height of one storey (floor to ceiling) in a building; 0: `height`.
    storey_height: float = 0.0

    @property
    def room(self) -> Polygon:
        return box(0, 0, self.width, self.depth)

    @property
    def obstacles(self) -> list[Box]:
        return [b for b in self.boxes if b.obstacle]

    @property
    def floors(self) -> int:
        return len(self.levels)

    def obstacles_on(self, level: int) -> list[Box]:
        """The obstacle boxes standing on floor `level` (every obstacle of a one-floor
        scene is on level 0)."""
        return [b for b in self.boxes if b.obstacle and b.level == level]

    def blocked_on(self, level: int | None = None) -> list[Polygon]:
        """Plan polygons not walkable on floor `level`: its obstacles' footprints and the
        floor's openings over stairwells. None: every obstacle (the one-floor rule)."""
        if level is None:
            return [b.footprint for b in self.obstacles]
        holes = [box(*r) for lv, r in self.openings if lv == level]
        return [b.footprint for b in self.obstacles_on(level)] + holes

    def walkable(self, level: int | None = None) -> Polygon:
        """Free floor: the room minus the obstacles (of floor `level`, when given)."""
        return self.room.difference(unary_union(self.blocked_on(level)))

    def level_of(self, y: float) -> int:
        """The storey whose floor is at or below height y (the lowest when below it)."""
        return max(0, int(np.searchsorted(np.asarray(self.levels), y + 1e-6, side="right")) - 1)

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
    """The mapped building. `full`: about 25 m x 13 m x 3 m; `small`: 12 m x 8 m x 3 m;
    `large`: 50 m x 13 m x 3 m, the full library's furniture twice, side by side in one
    hall (its west wall case once), about 600 photos: the mapping benchmark's largest
    size. Each box draws its own textures, so the two halves look alike only in layout."""
    if size == "large":
        full = library("full")
        W = 2 * full.width
        boxes = _room_shell(W, full.depth, full.height)
        inner = [b for b in full.boxes if b.kind not in ("wall", "floor", "ceiling")]
        boxes += inner
        boxes += [
            replace(b.moved(full.width, 0.0), label=f"{b.label}_east")
            for b in inner
            if b.label != "wallcase_west"
        ]
        return replace(
            full,
            name="library-large",
            width=W,
            boxes=tuple(boxes),
            lights=_lamps(W, full.depth, full.height, 4.0),
        )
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
    raise ValueError(f"unknown scene size {size!r} (small, full or large)")


def tworooms() -> Scene:
    """Two 8 m x 8 m rooms joined by a bare corridor 2 m long and 1.4 m wide: the scene
    made to fragment (issue 18). The walls between the rooms are solid blocks; the
    corridor's own walls are plain paint, so the few photos taken in it share little with
    either room."""
    W, D, H = 18.0, 8.0, 3.0
    boxes = _room_shell(W, D, H)
    # The partition, x 8-10, with the corridor at z 3.3-4.7: posters face the rooms only.
    faces = {"px": "wall", "nx": "wall"}
    for label, z0, z1 in (("partition_south", 0.0, 3.3), ("partition_north", 4.7, D)):
        box_ = Box(label, "wall", (8.0, 0, z0), (10.0, H, z1), faces, "painted", obstacle=True)
        boxes.append(box_)
    # Room A (west).
    boxes.append(_shelf_row("shelf_a", 3.0, 2.6, 3.5, 5.4, 2.0))
    boxes.append(_wall_case("wallcase_a", 2.0, 7.6, 6.0, 8.0, 2.2, "nz"))
    boxes += _table("table_a", 5.2, 4.0, 1.2, 0.8)
    boxes += _chair("chair_aa", 4.9, 3.35, "pz")
    boxes += _chair("chair_ab", 5.5, 4.65, "nz")
    boxes.append(_cabinet("cabinet_a", 1.5, 0.0, 3.5, 0.45, 1.1, "pz"))
    # Room B (east).
    boxes.append(_shelf_row("shelf_b", 14.5, 2.6, 15.0, 5.4, 2.0))
    # Not a second filing cabinet: two of one model, one in each room, looked alike
    # enough (87 inliers between photos of them) to join the rooms wrongly in one model.
    boxes.append(_wall_case("wallcase_b", 12.0, 0.0, 14.0, 0.45, 1.1, "pz"))
    boxes.append(_pillar("pillar_b", 12.6, 5.4, H))
    boxes.append(_desk("desk_b", 16.9, 5.6, 17.7, 7.2))
    boxes += _table("table_b", 12.8, 2.8, 1.2, 0.8)
    return Scene(
        "tworooms",
        W,
        D,
        H,
        tuple(boxes),
        _lamps(W, D, H, 3.5),
        blank_spans=(("wall_east", 3.4, 4.8), ("wall_south", 4.4, 5.8)),
        movable=("chair_aa", -0.5, -0.3),
    )


def _bench(label: str, x0, z0, x1, z1, h: float = 0.45) -> Box:
    return Box(label, "bench", (x0, 0, z0), (x1, h, z1), default="wood", obstacle=True)


# `varied` rooms: the photographer's loop runs LOOP_M from the walls; furniture against a
# wall is at most WALL_DEPTH_M deep, so the loop keeps its 0.3 m clearance.
LOOP_M = 1.5
WALL_DEPTH_M = 1.1
DENSITY = {  # free gap between two columns of interior furniture (m), chance of a gap column
    "sparse": ((2.4, 3.4), 0.3),
    "medium": ((1.9, 2.6), 0.15),
    "dense": ((1.6, 2.0), 0.0),
}


class _Boxes:
    """Boxes of a drawn layout, with fresh labels per kind."""

    def __init__(self):
        self.boxes: list[Box] = []
        self.n: dict[str, int] = {}

    def label(self, kind: str) -> str:
        self.n[kind] = self.n.get(kind, 0) + 1
        return f"{kind}_{self.n[kind]}"

    def table_group(self, rng, cx, cz, long_x: bool, sides=(True, True),
                    depth=(0.7, 0.9), tuck=(0.12, 0.32)) -> list[Box]:  # fmt: skip
        """A table (long side along x or z) with 0-2 chairs on each long side; `sides`
        says which long sides may have chairs (negative, positive), `tuck` how far a
        chair's centre stands out from the table's edge (m). Returns the boxes added."""
        start = len(self.boxes)
        a, b = rng.uniform(1.2, 1.8), rng.uniform(*depth)
        sx, sz = (a, b) if long_x else (b, a)
        self.boxes += _table(self.label("table"), cx, cz, sx, sz, rng.uniform(0.72, 0.78))
        for sgn, ok in zip((-1, 1), sides, strict=True):
            if not ok:
                continue
            k = int(rng.choice([0, 1, 1, 2, 2]))
            offs = [0.0] if k == 1 else [-a / 4, a / 4] if k == 2 else []
            for o in offs:
                o += rng.uniform(-0.08, 0.08)
                d = b / 2 + rng.uniform(*tuck)  # chair centre from the table centre
                if long_x:
                    self.boxes += _chair(self.label("chair"), cx + o, cz + sgn * d,
                                         "pz" if sgn < 0 else "nz")  # fmt: skip
                else:
                    self.boxes += _chair(self.label("chair"), cx + sgn * d, cz + o,
                                         "px" if sgn < 0 else "nx")  # fmt: skip
        return self.boxes[start:]


def _footprint_bounds(boxes: list[Box]) -> tuple[float, float, float, float]:
    return (min(b.min[0] for b in boxes), min(b.min[2] for b in boxes),
            max(b.max[0] for b in boxes), max(b.max[2] for b in boxes))  # fmt: skip


def _column(rng, kind: str, x0: float, z0: float, z1: float, H: float) -> list[Box]:
    """One column of interior furniture starting at x = x0 within z0..z1 (boxes only; the
    caller checks the column's width)."""
    c = _Boxes()
    c.n = _column.counts  # labels stay unique across columns
    zl = z1 - z0
    if kind == "shelves":
        d, h = rng.uniform(0.45, 0.6), rng.uniform(1.5, 2.2)
        if zl > 4.5 and rng.random() < 0.5:  # two short cases with a cross aisle
            gap = rng.uniform(1.3, 1.8)
            la = rng.uniform(1.4, zl - gap - 1.4)
            c.boxes.append(_shelf_row(c.label("shelf"), x0, z0, x0 + d, z0 + la, h))
            c.boxes.append(_shelf_row(c.label("shelf"), x0, z0 + la + gap, x0 + d, z1, h))
        else:
            length = rng.uniform(max(1.5, 0.5 * zl), zl)
            s = z0 + rng.uniform(0, zl - length)
            c.boxes.append(_shelf_row(c.label("shelf"), x0, s, x0 + d, s + length, h))
    elif kind == "tables":
        long_x = bool(rng.random() < 0.5)
        n = 1 if zl < 4.0 else int(rng.integers(1, 3))
        half = 1.1 if long_x else 0.7  # half width in x with chairs
        for k in range(n):
            cz = z0 + (k + 0.5) * zl / n + rng.uniform(-0.2, 0.2)
            c.table_group(rng, x0 + half, cz, long_x)
    elif kind == "cabinets":
        n = int(rng.integers(1, 4))
        zc = z0 + rng.uniform(0.3, max(0.31, zl - 2.0))
        w, zz = rng.uniform(0.45, 0.9), zc
        for _ in range(n):
            length = rng.uniform(0.6, 1.3)
            if zz + length > z1:
                break
            c.boxes.append(_cabinet(c.label("cabinet"), x0, zz, x0 + w, zz + length,
                                    rng.uniform(0.8, 1.3), "px" if rng.random() < 0.5 else "nx"))  # fmt: skip
            zz += length + rng.choice([0.0, 0.0, 0.15])
    elif kind == "benches":
        for _ in range(int(rng.integers(1, 3))):
            length = rng.uniform(1.2, 2.0)
            s = z0 + rng.uniform(0, zl - length)
            if any(b.min[2] < s + length + 0.8 and s < b.max[2] + 0.8 for b in c.boxes):
                continue
            c.boxes.append(_bench(c.label("bench"), x0, s, x0 + 0.4, s + length))
    elif kind == "pillars":
        sz = rng.uniform(0.35, 0.6)
        for k in range(int(rng.integers(1, 3))):
            cz = z0 + (k + 0.5) * zl / 2 + rng.uniform(-0.5, 0.5) if zl > 3 else (z0 + z1) / 2
            c.boxes.append(_pillar(c.label("pillar"), x0 + sz / 2, cz, H, sz))
            if zl <= 3:
                break
    elif kind == "desk":
        w, length = rng.uniform(0.6, 0.9), rng.uniform(1.2, 2.0)
        s = z0 + rng.uniform(0, max(0.0, zl - length))
        c.boxes.append(_desk(c.label("desk"), x0, s, x0 + w, s + min(length, zl)))
    return c.boxes


_column.counts = {}


def _wall_items(rng, b: _Boxes, W: float, D: float, H: float, keep_free) -> None:
    """Furniture against the walls: wall cases, low cabinets, tables with chairs. Along
    each wall, items and gaps alternate; `keep_free` (plan polygons) stay empty."""
    for wall in ("north", "west", "south", "east"):
        length = W if wall in ("north", "south") else D
        s = rng.uniform(1.2, 2.0)  # corners stay free: the walls' items never meet
        while s < length - 2.2:
            kind = rng.choice(["gap", "wallcase", "cabinet", "table"], p=[0.35, 0.3, 0.2, 0.15])
            size = rng.uniform(1.2, 4.0) if kind != "table" else 1.9
            size = min(size, length - 1.2 - s)
            if kind == "gap" or size < 1.0:
                s += rng.uniform(0.8, 2.5)
                continue
            depth = {"wallcase": rng.uniform(0.35, 0.45), "cabinet": rng.uniform(0.45, 0.6),
                     "table": rng.uniform(0.6, 0.75)}[kind]  # fmt: skip
            # (a, b) along the wall, (0, depth) away from it, as plan x/z boxes.
            if wall == "north":
                x0, z0, x1, z1, front = s, D - depth, s + size, D, "nz"
            elif wall == "south":
                x0, z0, x1, z1, front = s, 0.0, s + size, depth, "pz"
            elif wall == "west":
                x0, z0, x1, z1, front = 0.0, s, depth, s + size, "px"
            else:
                x0, z0, x1, z1, front = W - depth, s, W, s + size, "nx"
            # Chairs in front of a wall table reach 0.35 m further.
            reach = 0.4 if kind == "table" else 0.0
            grown = box(x0 - reach, z0 - reach, x1 + reach, z1 + reach)
            if any(grown.intersects(k) for k in keep_free):
                s += size + 0.5
                continue
            if kind == "wallcase":
                b.boxes.append(_wall_case(b.label("wallcase"), x0, z0, x1, z1,
                                          rng.uniform(1.8, min(2.4, H - 0.3)), front))  # fmt: skip
            elif kind == "cabinet":
                b.boxes.append(_cabinet(b.label("cabinet"), x0, z0, x1, z1,
                                        rng.uniform(0.8, 1.3), front))  # fmt: skip
            else:
                cx, cz = (x0 + x1) / 2, (z0 + z1) / 2
                long_x = wall in ("north", "south")
                # Chairs only on the side away from the wall, tucked in: the group stays
                # within WALL_DEPTH_M of the wall.
                away_neg = wall in ("north", "east")
                group = b.table_group(rng, cx, cz, long_x, sides=(away_neg, not away_neg),
                                      depth=(0.6, 0.75), tuck=(0.1, 0.18))  # fmt: skip
                tb = group[0]
                dx = {"west": -tb.min[0], "east": W - tb.max[0]}.get(wall, 0.0)
                dz = {"south": -tb.min[2], "north": D - tb.max[2]}.get(wall, 0.0)
                del b.boxes[-len(group) :]
                b.boxes += [k.moved(dx, dz) for k in group]
            s += size + rng.uniform(0.3, 1.5)


def _spread(n: int, k: int) -> list[int]:
    """Up to k of range(n), evenly spread (the photographer walks at most k aisles)."""
    if n <= k:
        return list(range(n))
    return sorted({int(round(v)) for v in np.linspace(0, n - 1, k)})


def varied(seed: int, attempt: int = 0) -> Scene:
    """A library-like room drawn from `seed`: its size and aspect, the furniture and its
    density, the floor's tone. Interior furniture stands in columns along z with the
    photographer's aisles between them; furniture against the walls is at most
    WALL_DEPTH_M deep. `attempt` draws another layout for the same seed (the generator
    retries when the photographer's walk does not fit)."""
    rng = np.random.default_rng([seed, 11, attempt])
    W = float(rng.uniform(11.0, 19.0))
    D = float(np.clip(W / rng.uniform(1.2, 2.0), 8.0, 12.5))
    H = float(rng.uniform(2.7, 3.3))
    density = str(rng.choice(list(DENSITY)))
    (gap_lo, gap_hi), p_gap = DENSITY[density]
    m = LOOP_M
    za, zb = m + 0.9, D - m - 0.9  # the aisles' ends and the transit line
    z0, z1 = za + 0.5, zb - 0.5  # interior furniture
    boxes = _room_shell(W, D, H)
    _column.counts = {}
    kinds = ["shelves", "tables", "cabinets", "benches", "pillars", "desk"]
    weights = np.array([0.34, 0.26, 0.16, 0.08, 0.1, 0.06])
    x = m + rng.uniform(0.7, 1.4)
    aisles: list[float] = []
    interior: list[Box] = []
    while True:
        if rng.random() < p_gap:
            x += rng.uniform(0.8, 1.6)
            continue
        kind = str(rng.choice(kinds, p=weights))
        col = _column(rng, kind, x, z0, z1, H)
        if not col:
            continue
        x0, _, x1, _ = _footprint_bounds(col)
        if x1 > W - m - 0.7:
            break
        # Columns start at x but chairs may reach back past it: shift the column so its
        # footprint starts at x.
        col = [b.moved(x - x0, 0.0) for b in col]
        x1 += x - x0
        interior += col
        gap = rng.uniform(gap_lo, gap_hi)
        aisles.append(x1 + gap / 2)
        x = x1 + gap
    # The aisle after the last column, when the loop does not pass close by.
    if aisles and aisles[-1] > W - m - 0.9:
        aisles.pop()
    # Blank stretches of wall for the `blank` queries, kept free of wall furniture.
    e0 = float(rng.uniform(1.2, D - 2.6))
    s0 = float(rng.uniform(1.2, W - 2.6))
    keep_free = [box(W - 1.2, e0 - 0.3, W, e0 + 1.7), box(s0 - 0.9, 0.0, s0 + 1.3, 1.2)]
    walls = _Boxes()
    walls.n = _column.counts
    _wall_items(rng, walls, W, D, H, keep_free)
    boxes += interior + walls.boxes
    tone = float(rng.uniform(0.45, 1.15))  # darker ... lighter than the default floor
    floor_rgb = tuple(int(np.clip(c * tone, 30, 235)) for c in (172, 165, 152))
    chairs = [b.label for b in boxes if b.kind == "chair"]
    movable_label = (chairs or [b.label for b in boxes if b.obstacle and b.kind != "pillar"])[0]
    return Scene(
        f"library-varied-{seed}",
        W,
        D,
        H,
        tuple(boxes),
        _lamps(W, D, H, float(rng.uniform(3.0, 4.5))),
        blank_spans=(("wall_east", e0, e0 + 1.4), ("wall_south", s0 + 0.2, s0 + 1.6)),
        movable=(movable_label, -0.5, -0.3),
        floor_rgb=floor_rgb,
        aisles=tuple(aisles[k] for k in _spread(len(aisles), 4)),
        aisle_z=(za, zb),
    )


# A building of storeys (`building`): each a 3.0 m room on a 0.4 m slab.
STOREY_ROOM_M = 3.0
SLAB_M = 0.4
STOREY_M = STOREY_ROOM_M + SLAB_M
# A straight stair: 17 risers of 0.2 m (one storey), 16 treads of 0.28 m going, 1.1 m wide
# (not 1.2: the photographer's loop 1.5 m from the wall keeps its 0.3 m from the railing
# upstairs), against the west wall (even storeys) or the east wall (odd), rising to +z
# from STAIR_Z0; APPROACH_M: where the walk leaves / arrives on the floor, off the stair.
STAIR_RISERS, STAIR_RISE_M, STAIR_GOING_M, STAIR_WIDTH_M = 17, 0.2, 0.28, 1.1
STAIR_Z0 = 1.5
APPROACH_M = 0.3
RAILING_M = 0.05
LIFT = (10.8, 6.8, 12.0, 8.0)  # the lift shaft in the north-east corner (x0, z0, x1, z1)
LIFT_FOOT = (11.4, 6.3)  # in front of its doors (they face -z)


def _on_floor(b: Box, level: int, y0: float, prefix: str = "") -> Box:
    """Box `b` (built on a floor at y = 0) standing on floor `level` at height y0."""
    return replace(
        b,
        label=prefix + b.label,
        min=(b.min[0], b.min[1] + y0, b.min[2]),
        max=(b.max[0], b.max[1] + y0, b.max[2]),
        level=level,
    )


def _stair_box(level: int) -> tuple[float, float]:
    """Plan x range of the stair rising from floor `level`."""
    return (0.0, STAIR_WIDTH_M) if level % 2 == 0 else (12.0 - STAIR_WIDTH_M, 12.0)


def _stairs(level: int, y0: float) -> tuple[list[Box], dict]:
    """The steps rising from floor `level` (at y0) to the next, and their connector."""
    x0, x1 = _stair_box(level)
    treads = STAIR_RISERS - 1
    boxes = []
    for k in range(1, treads + 1):
        z0 = STAIR_Z0 + (k - 1) * STAIR_GOING_M
        boxes.append(
            Box(
                f"stair{level}_step_{k:02d}",
                "stairs",
                (x0, y0, z0),
                (x1, y0 + k * STAIR_RISE_M, z0 + STAIR_GOING_M),
                {"py": "wood"},
                default="stone",
                obstacle=True,
                level=level,
            )
        )
    run = treads * STAIR_GOING_M
    rise = STAIR_RISERS * STAIR_RISE_M
    slope = math.hypot(run, rise)
    xc = (x0 + x1) / 2
    z_top = STAIR_Z0 + run
    conn = {
        "kind": "stairs",
        "label": f"stair{level}",
        "level_a": level,
        "level_b": level + 1,
        "foot_a": [xc, STAIR_Z0 - APPROACH_M],
        "foot_b": [xc, round(z_top + APPROACH_M, 6)],
        # The same as nav/levels.json spells a connector (pipeline/navigation).
        "levels": [level, level + 1],
        "feet": [[xc, STAIR_Z0 - APPROACH_M], [xc, round(z_top + APPROACH_M, 6)]],
        # Foot to the first riser, up the pitch line to the top nosing, on to the top foot.
        "length_m": round(2 * APPROACH_M + slope, 6),
        "slope_m": round(slope, 6),
        "approach_m": APPROACH_M,
        "bottom": [xc, y0, STAIR_Z0],
        "top": [xc, round(y0 + rise, 6), round(z_top, 6)],
        "footprint": [x0, STAIR_Z0, x1, round(z_top, 6)],
        "risers": STAIR_RISERS,
        "rise_m": STAIR_RISE_M,
        "going_m": STAIR_GOING_M,
        "width_m": STAIR_WIDTH_M,
        "axis": "+z",
    }
    return boxes, conn


def _slab(level: int, y0: float, W: float, D: float, hole) -> list[Box]:
    """The slab over floor `level` (its underside is that floor's ceiling, at y0), cut
    around `hole` (x0, z0, x1, z1) or whole."""
    t = 0.2
    y1 = y0 + SLAB_M
    faces = {"ny": "ceiling", "py": "floor"}
    pieces = []
    if hole is None:
        pieces.append(("", -t, -t, W + t, D + t))
    else:
        hx0, hz0, hx1, hz1 = hole
        pieces += [
            ("_s", -t, -t, W + t, hz0),
            ("_n", -t, hz1, W + t, D + t),
            ("_w", -t, hz0, hx0, hz1),
            ("_e", hx1, hz0, W + t, hz1),
        ]
    return [
        Box(f"slab{level}{sfx}", "slab", (a, y0, b), (c, y1, d), faces, "stone", level=level)
        for sfx, a, b, c, d in pieces
        if c - a > 1e-9 and d - b > 1e-9
    ]


def _upper_floor(k: int) -> list[Box]:
    """The furniture of an upper storey (built at y = 0): shelves across the room instead
    of along it, a table turned the other way, wall cases on other walls."""
    boxes = [
        _shelf_row("shelf_1", 3.2, 2.4, 6.2, 2.9, 2.0),
        _shelf_row("shelf_2", 3.2, 4.6, 6.2, 5.1, 2.0),
        _wall_case("wallcase_south", 3.0, 0.0, 7.0, 0.4, 2.2, "pz"),
        _cabinet("cabinet_1", 6.5, 7.55, 8.5, 8.0, 1.2, "nz"),
        _bench("bench_1", 3.5, 7.0, 5.5, 7.4),
    ]
    boxes += _table("table_1", 8.2, 4.2, 0.8, 1.4)
    boxes += _chair("chair_1a", 7.55, 3.9, "px")
    boxes += _chair("chair_1b", 8.85, 4.5, "nx")
    boxes.append(_pillar("pillar_1", 9.3, 5.6, STOREY_ROOM_M))
    return boxes


def building(floors: int = 2, size: str = "small") -> Scene:
    """A building of `floors` storeys (issue 19): each a 12 m x 8 m x 3 m library room on
    a 0.4 m slab (floor k at y = 3.4 k). Floor 0 is the `small` library (same boxes and
    labels, its ceiling the slab above); upper floors have other furniture and labels
    `f<k>_...` (so other books and posters). A straight stair (STAIR_*) rises from each
    floor but the top one, against the west wall from even floors and the east wall from
    odd ones, through an opening in the slab above, railed on the upper floor; a lift
    shaft stands in the north-east corner of every floor, its doors facing -z. Stairs and
    lift are obstacles on each floor's plan, the opening too; their runs are
    `Scene.connectors`."""
    if size != "small":
        raise ValueError(f"a building is made of `small` floors, not {size!r}")
    if floors < 2:
        raise ValueError("a building has 2 floors or more (one floor: library('small'))")
    base = library("small")
    W, D, H = base.width, base.depth, STOREY_ROOM_M
    levels = tuple(round(k * STOREY_M, 6) for k in range(floors))
    boxes: list[Box] = []
    lights: list[tuple[float, float, float]] = []
    connectors: list[dict] = []
    openings = []
    stairs: dict[int, dict] = {}
    for k, y0 in enumerate(levels):
        if k + 1 < floors:
            steps, conn = _stairs(k, y0)
            stairs[k] = conn
            boxes += steps
    for k, y0 in enumerate(levels):
        pre = f"f{k}_" if k else ""
        if k == 0:
            boxes += [b for b in base.boxes if b.kind != "ceiling"]
        else:
            boxes += [_on_floor(b, k, y0, pre) for b in _room_shell(W, D, H) if b.kind == "wall"]
            boxes += [_on_floor(b, k, y0, pre) for b in _upper_floor(k)]
        lift = Box("lift", "lift", (LIFT[0], 0, LIFT[1]), (LIFT[2], H, LIFT[3]),
                   {"nz": "lift_door"}, default="metal", obstacle=True)  # fmt: skip
        boxes.append(_on_floor(lift, k, y0, f"f{k}_"))
        lights += [(x, y + y0, z) for x, y, z in _lamps(W, D, H, 3.5)]
        if k + 1 < floors:
            hole = tuple(stairs[k]["footprint"])
            boxes += _slab(k, y0 + H, W, D, hole)
            openings.append((k + 1, hole))
            # The railing around the opening upstairs: its open side and its south end.
            hx0, hz0, hx1, hz1 = hole
            r = RAILING_M
            if hx0 <= 0.0:
                rails = [(hx1, hz0 - r, hx1 + r, hz1), (hx0, hz0 - r, hx1 + r, hz0)]
            else:
                rails = [(hx0 - r, hz0 - r, hx0, hz1), (hx0 - r, hz0 - r, hx1, hz0)]
            for i, (a, b, c, d) in enumerate(rails):
                rail = Box(f"railing_{i}", "railing", (a, 0, b), (c, 1.0, d), default="wood",
                           obstacle=True)  # fmt: skip
                boxes.append(_on_floor(rail, k + 1, levels[k + 1], f"f{k + 1}_"))
            connectors.append(stairs[k])
            connectors.append(
                {
                    "kind": "lift",
                    "label": f"lift{k}",
                    "level_a": k,
                    "level_b": k + 1,
                    "foot_a": list(LIFT_FOOT),
                    "foot_b": list(LIFT_FOOT),
                    "levels": [k, k + 1],
                    "feet": [list(LIFT_FOOT), list(LIFT_FOOT)],
                    "length_m": STOREY_M,  # the car's vertical ride
                    "footprint": list(LIFT),
                }
            )
        else:
            top = Box("ceiling", "ceiling", (-0.2, H, -0.2), (W + 0.2, H + 0.1, D + 0.2),
                      {"ny": "ceiling"})  # fmt: skip
            boxes.append(_on_floor(top, k, y0, f"f{k}_"))
    return replace(
        base,
        name=f"building-small-{floors}f",
        height=levels[-1] + H,
        boxes=tuple(boxes),
        lights=tuple(lights),
        levels=levels,
        connectors=tuple(connectors),
        openings=tuple(openings),
        storey_height=H,
    )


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


def free_of_obstacles(
    scene: Scene, x: float, z: float, clearance: float, level: int | None = None
) -> bool:
    """Whether plan point (x, z) is `clearance` from the walls and from every obstacle (of
    floor `level` of a building, with its stairwell openings, when given)."""
    from shapely.geometry import Point

    p = Point(x, z)
    if not scene.room.buffer(-clearance).contains(p):
        return False
    if level is None:
        return all(b.footprint.distance(p) >= clearance for b in scene.obstacles)
    return all(f.distance(p) >= clearance for f in scene.blocked_on(level))


def angle_wrap(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


__all__ = [
    "Box",
    "Scene",
    "library",
    "building",
    "varied",
    "annex",
    "face_frame",
    "free_of_obstacles",
    "angle_wrap",
]
