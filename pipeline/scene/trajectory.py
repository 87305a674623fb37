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


class Walker:
    def __init__(self, scene: Scene, rng: np.random.Generator):
        self.scene, self.rng = scene, rng
        self.shots: list[Shot] = []
        self.phase = rng.uniform(0, 2 * math.pi)
        self.heading: float | None = None

    def _height(self) -> float:
        self.phase += self.rng.uniform(0.2, 0.5)
        return 1.55 + 0.12 * math.sin(self.phase)

    def shoot(self, x: float, z: float, heading: float, segment: str) -> None:
        if not free_of_obstacles(self.scene, x, z, CLEARANCE):
            raise ValueError(f"camera at ({x:.2f}, {z:.2f}) is not in free space")
        pitch = self.rng.uniform(-7, 1)
        roll = self.rng.uniform(-1.5, 1.5)
        pose = look_pose((x, self._height(), z), heading, pitch, roll)
        self.shots.append(Shot(pose, segment))
        self.heading = heading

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


def perturbed(
    scene: Scene, base: Pose, rng, max_shift: float, yaw: tuple[float, float], pitch=(-6.0, 3.0)
) -> Pose | None:
    """A view near `base`: shifted up to max_shift in plan, turned by a yaw in `yaw` (deg,
    either sign), or None when that spot is not free."""
    for _ in range(50):
        ang = rng.uniform(0, 2 * math.pi)
        r = rng.uniform(0.3 * max_shift, max_shift)
        c = base.center + np.array([r * math.cos(ang), rng.uniform(-0.05, 0.05), r * math.sin(ang)])
        if not free_of_obstacles(scene, c[0], c[2], CLEARANCE):
            continue
        dyaw = rng.uniform(*yaw) * rng.choice([-1, 1])
        return look_pose(
            c, angle_wrap(base.heading_deg + dyaw), rng.uniform(*pitch), rng.uniform(-2, 2)
        )
    return None
