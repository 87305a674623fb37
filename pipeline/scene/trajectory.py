"""The photographer's walk (the study's protocol) and the query views.

Mapping: a loop one way, the same loop the other way, then up and down the aisles; steps of
0.6-1.0 m, a photo every 15 degrees of turn, the camera at 1.4-1.7 m and turned 45 degrees
off the walking direction towards what is being mapped.

At a corner the photographer turns while walking on, as a capture guide asks: each photo of
the turn is taken TURN_WALK metres further along the next leg. A turn on the spot gives
photos with no baseline between them; what they see first (the next wall) cannot be
triangulated, and an incremental mapper loses the thread there (measured on the full scene:
the corner turns split the first 75 photos into 4 models once wrong pairs were refused).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.geometry import Pose, look_pose
from pipeline.scene.layout import Scene, angle_wrap, free_of_obstacles

TURN_STEP = 15.0
TURN_WALK = 0.2  # metres walked between two photos of a turn
CLEARANCE = 0.3


@dataclass(frozen=True)
class Shot:
    pose: Pose
    segment: str
    # A building's storey (the one whose floor is at or below the photographer's feet) and
    # the height of what they stand on (a floor or a stair's tread).
    level: int = 0
    ground: float = 0.0


class Walker:
    def __init__(self, scene: Scene, rng: np.random.Generator):
        self.scene, self.rng = scene, rng
        self.shots: list[Shot] = []
        self.phase = rng.uniform(0, 2 * math.pi)
        self.heading: float | None = None
        # The floor walked on (a building's storey; None: a one-floor scene's rule, every
        # obstacle) and the height the photographer stands at.
        self.level: int | None = None
        self.ground = 0.0

    def _height(self) -> float:
        self.phase += self.rng.uniform(0.2, 0.5)
        return 1.55 + 0.12 * math.sin(self.phase)

    def on_floor(self, level: int) -> None:
        self.level, self.ground = level, self.scene.levels[level]

    def shoot(self, x: float, z: float, heading: float, segment: str) -> None:
        if not free_of_obstacles(self.scene, x, z, CLEARANCE, self.level):
            raise ValueError(f"camera at ({x:.2f}, {z:.2f}) is not in free space")
        pitch = self.rng.uniform(-7, 1)
        roll = self.rng.uniform(-1.5, 1.5)
        if self.level is None:
            pose = look_pose((x, self._height(), z), heading, pitch, roll)
            self.shots.append(Shot(pose, segment))
        else:
            pose = look_pose((x, self.ground + self._height(), z), heading, pitch, roll)
            self.shots.append(Shot(pose, segment, self.level, self.ground))
        self.heading = heading

    def climb(self, conn: dict, segment: str = "stairs_up", every: int = 1) -> None:
        """Walk up stair connector `conn` (layout._stairs) from its foot on floor level_a
        to its top on level_b: a photo from the foot, then one on every `every`-th tread,
        looking up along the flight and, in turn, across at the stairwell's walls, the
        camera 1.55 m above the tread; a last photo at the top foot."""
        x0, z0, x1, z1 = conn["footprint"]
        xc = (x0 + x1) / 2
        la, lb = conn["level_a"], conn["level_b"]
        ya = self.scene.levels[la]
        wall = 180.0 if x0 <= 0.0 else 0.0  # the stairwell's side wall (west or east)
        # Headings along the flight (+z is 90 deg), swaying to the wall and to the open side.
        sway = (0.0, 25.0, 0.0, -25.0)
        toward_wall = 1.0 if wall == 180.0 else -1.0
        fa, fb = conn["foot_a"], conn["foot_b"]
        self.on_floor(la)
        self.shoot(fa[0], fa[1] - 0.05, 90.0, segment)  # a little back: the 0.3 m clearance
        treads = conn["risers"] - 1
        for k in range(1, treads + 1):
            if k % every:
                continue
            z = z0 + (k - 0.5) * conn["going_m"]
            x = xc + self.rng.uniform(-0.1, 0.1)
            if not (x0 + CLEARANCE <= x <= x1 - CLEARANCE and z0 < z < z1):
                raise ValueError(f"camera at ({x:.2f}, {z:.2f}) is off the stair")
            self.ground = round(ya + k * conn["rise_m"], 6)
            heading = 90.0 + toward_wall * sway[k % len(sway)] * self.rng.uniform(0.8, 1.2)
            # Looking up the flight (the treads ahead rise with it), less when turned aside.
            pitch = self.rng.uniform(-2.0, 4.0) if k % 2 else self.rng.uniform(6.0, 14.0)
            pose = look_pose((x, self.ground + self._height(), z), heading, pitch,
                             self.rng.uniform(-1.5, 1.5))  # fmt: skip
            self.shots.append(Shot(pose, segment, la, self.ground))
            self.heading = heading
        self.on_floor(lb)
        self.shoot(fb[0], fb[1] + 0.05, 90.0, segment)

    def turn_to(
        self,
        x: float,
        z: float,
        heading: float,
        segment: str,
        direction: int = 0,
        along: tuple[float, float] | None = None,
    ) -> float:
        """Turn to `heading`, a photo every ~15 degrees of turn. With `along` (a unit vector
        in plan) each photo of the turn is taken TURN_WALK further that way; returns the
        distance walked."""
        if self.heading is None:
            self.shoot(x, z, heading, segment)
            return 0.0
        delta = angle_wrap(heading - self.heading)
        if direction and np.sign(delta) != direction and abs(delta) > 1e-6:
            delta += 360.0 * direction
        n = int(math.ceil(abs(delta) / TURN_STEP - 1e-9))
        start = self.heading
        step = TURN_WALK if along is not None else 0.0
        ux, uz = along if along is not None else (0.0, 0.0)
        for k in range(1, n + 1):
            self.shoot(
                x + ux * step * k, z + uz * step * k, angle_wrap(start + delta * k / n), segment
            )
        return step * n

    def walk(
        self, path: list[tuple[float, float]], offset: float, segment: str, closed=False
    ) -> None:
        """Walk a polyline, camera turned `offset` degrees off the walking direction (positive
        turns towards +heading), turning while walking on at each corner."""
        pts = [np.array(p, float) for p in path]
        if closed:
            pts.append(pts[0])
        for a, b in zip(pts[:-1], pts[1:], strict=True):
            d = b - a
            length = float(np.linalg.norm(d))
            walk_heading = math.degrees(math.atan2(d[1], d[0]))
            u = (float(d[0] / length), float(d[1] / length))
            walked = self.turn_to(a[0], a[1], angle_wrap(walk_heading + offset), segment, along=u)
            if walked >= length - 0.3:
                raise ValueError(f"leg of {length:.2f} m too short for its turn ({walked:.2f} m)")
            # Steps of 0.6-1.0 m over the rest of the leg: split it evenly, jitter each stop.
            start = a + d * (walked / length)
            rest = length - walked
            n = max(1, round(rest / 0.8))
            for k in range(1, n):
                s = (k + self.rng.uniform(-0.12, 0.12)) * rest / n
                p = start + d * (s / length)
                self.shoot(p[0], p[1], angle_wrap(walk_heading + offset), segment)
        self.turn_to(pts[-1][0], pts[-1][1], self.heading, segment)


def _rect(x0, z0, x1, z1):
    # Counter-clockwise in the (x, z) plane as plotted with z up.
    return [(x0, z0), (x1, z0), (x1, z1), (x0, z1)]


def mapping_walk(scene: Scene, size: str, rng: np.random.Generator) -> list[Shot]:
    w = Walker(scene, rng)
    W, D = scene.width, scene.depth
    if size == "small":
        m = 1.5
        # One clockwise loop looking in at the furniture and across at the far walls.
        w.walk(_rect(m, m, W - m, D - m)[::-1], -50.0, "loop_cw", closed=True)
        return w.shots
    if size == "tworooms":
        # A clockwise loop in each room, looking in; between them, the corridor walked
        # once, looking along it (layout.tworooms).
        w.walk([(6.5, 4.0), (6.5, 1.5), (1.5, 1.5), (1.5, 6.5), (6.5, 6.5)], -50.0,
               "room_a", closed=True)  # fmt: skip
        w.walk([(6.5, 4.0), (11.5, 4.0)], 0.0, "corridor")
        w.walk([(11.5, 4.0), (11.5, 6.5), (16.5, 6.5), (16.5, 1.5), (11.5, 1.5)], -50.0,
               "room_b", closed=True)  # fmt: skip
        return w.shots
    m = 1.5
    loop = _rect(m, m, W - m, D - m)
    w.walk(loop, -45.0, "loop_ccw", closed=True)
    w.walk([loop[0], *loop[:0:-1]], -45.0, "loop_cw", closed=True)  # back the other way
    # The aisles between and beside the bookcases, up one side and back down the other.
    if scene.aisles:  # a drawn layout (layout.varied) says where its aisles are
        aisles, (za, zb) = list(scene.aisles), scene.aisle_z
        if not aisles:
            return w.shots
    else:
        shelf_x = sorted(b.min[0] for b in scene.boxes if b.label.startswith("shelf_"))
        aisles = [x + 0.5 + 0.85 for x in shelf_x[:-1]]
        za, zb = 2.4, 10.6
    w.walk([(m, m), (aisles[0], za)], 0.0, "transit")
    for k, x in enumerate(aisles):
        w.walk([(x, za), (x, zb)], 50.0, "aisle")
        w.walk([(x, zb), (x, za)], 50.0, "aisle")
        if k + 1 < len(aisles):
            w.walk([(x, za), (aisles[k + 1], za)], 0.0, "transit")
    return w.shots


def building_walk(scene: Scene, rng: np.random.Generator, every: int = 1) -> list[Shot]:
    """The study's protocol on each storey of a building (layout.building): the small
    loop (clockwise, looking in, 1.5 m from the walls) at the floor's height, and between
    storeys the stair walked up (Walker.climb). Segments: "floor<k>_loop", "stairs_up".
    Each loop starts and ends at the corner next to where the photographer arrived
    (floor 0: by the first stair's foot); from there to the next stair's foot is walked
    without photos."""
    w = Walker(scene, rng)
    W, D = scene.width, scene.depth
    m = 1.5
    corners = [(m, m), (m, D - m), (W - m, D - m), (W - m, m)]  # clockwise
    stairs = {c["level_a"]: c for c in scene.connectors if c["kind"] == "stairs"}

    def nearest(p) -> int:
        return int(np.argmin([math.dist(p, c) for c in corners]))

    here = stairs[0]["foot_a"] if 0 in stairs else corners[0]
    for k in range(scene.floors):
        w.on_floor(k)
        i = nearest(here)
        w.walk(corners[i:] + corners[:i], -50.0, f"floor{k}_loop", closed=True)
        if k in stairs:
            w.climb(stairs[k], "stairs_up", every)
            here = stairs[k]["foot_b"]
    return w.shots


def perturbed(
    scene: Scene,
    base: Pose,
    rng,
    max_shift: float,
    yaw: tuple[float, float],
    pitch=(-6.0, 3.0),
    level: int | None = None,
) -> Pose | None:
    """A view near `base`: shifted up to max_shift in plan, turned by a yaw in `yaw` (deg,
    either sign), or None when that spot is not free (on floor `level` of a building)."""
    for _ in range(50):
        ang = rng.uniform(0, 2 * math.pi)
        r = rng.uniform(0.3 * max_shift, max_shift)
        c = base.center + np.array([r * math.cos(ang), rng.uniform(-0.05, 0.05), r * math.sin(ang)])
        if not free_of_obstacles(scene, c[0], c[2], CLEARANCE, level):
            continue
        dyaw = rng.uniform(*yaw) * rng.choice([-1, 1])
        return look_pose(
            c, angle_wrap(base.heading_deg + dyaw), rng.uniform(*pitch), rng.uniform(-2, 2)
        )
    return None
