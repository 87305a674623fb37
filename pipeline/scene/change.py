"""Buildings change: the same scene after K pieces of low furniture were moved, removed or
added and one wall's posters replaced, and the photos a contributor takes of the changed
area (issue 18: `indoornav scene generate ... --changed K`).

What moves is a *group*: a table with its legs and the chairs around it, a chair, a
cabinet, a bench or a desk (a piece of low furniture whose footprints lie within 0.35 m of
each other, with the parts named after them: `table_1_leg0`, `chair_1a_back`). Shelves,
pillars and wall cases stay: a refit moves tables, not walls. A group moved or added
lands where its footprint keeps `CLEAR_M` from every other obstacle and the walls, so the
room stays walkable around it and the photographer can stand there.

The refresh photo set circles each changed place (where a group was and where it is
now): photos on a ring of 1.6-2.4 m every 20 degrees looking at its centre, in the room's
new state, at most `MAX_PHOTOS` in all."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from shapely.geometry import Point
from shapely.ops import unary_union

from pipeline.geometry import look_pose
from pipeline.scene.layout import Box, Scene, free_of_obstacles
from pipeline.scene.trajectory import CLEARANCE, Shot

MOVABLE_KINDS = ("table", "chair", "cabinet", "bench", "desk")
GROUP_GAP_M = 0.35
CLEAR_M = 0.9
MAX_PHOTOS = 60
RING_STEP_DEG = 20.0
ACTIONS = ("moved", "removed", "added")


def _owner(label: str) -> str:
    return label.rsplit("_", 1)[0]


def groups(scene: Scene) -> list[list[Box]]:
    """The movable groups of the scene, each with its parts, in the order of the scene."""
    movable = [b for b in scene.obstacles if b.kind in MOVABLE_KINDS]
    # Union-find over footprints closer than GROUP_GAP_M.
    parent = list(range(len(movable)))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, a in enumerate(movable):
        for j in range(i + 1, len(movable)):
            if a.footprint.distance(movable[j].footprint) < GROUP_GAP_M:
                parent[find(i)] = find(j)
    by_root: dict[int, list[Box]] = {}
    for i, b in enumerate(movable):
        by_root.setdefault(find(i), []).append(b)
    labels = {b.label: r for r, bs in by_root.items() for b in bs}
    for b in scene.boxes:  # legs and chair backs go with what they belong to
        if not b.obstacle and _owner(b.label) in labels:
            by_root[labels[_owner(b.label)]].append(b)
    first = {r: min(movable.index(b) for b in bs if b in movable) for r, bs in by_root.items()}
    return [by_root[r] for r in sorted(by_root, key=first.get)]


def footprint(group: list[Box]):
    return unary_union([b.footprint for b in group if b.obstacle])


def _fits(scene: Scene, shape, others) -> bool:
    if not scene.room.buffer(-CLEAR_M).contains(shape):
        return False
    return all(shape.distance(o) >= CLEAR_M for o in others)


def _moved(group: list[Box], dx: float, dz: float, suffix: str = "") -> list[Box]:
    out = []
    for b in group:
        b = b.moved(dx, dz)
        if suffix:
            head, _, tail = b.label.partition("_")  # "table_1_leg0" -> "table_1n_leg0"
            num, sep, rest = tail.partition("_")
            b = replace(b, label=f"{head}_{num}{suffix}{sep}{rest}")
        out.append(b)
    return out


def _place(scene, rng, group, others, lo: float, hi: float) -> tuple[float, float] | None:
    """An offset of `lo`..`hi` metres (any direction) at which `group` fits."""
    for _ in range(400):
        r, a = rng.uniform(lo, hi), rng.uniform(0, 2 * math.pi)
        dx, dz = r * math.cos(a), r * math.sin(a)
        moved = footprint(_moved(group, dx, dz))
        if _fits(scene, moved, others):
            return dx, dz
    return None


def changed_scene(scene: Scene, k: int, seed: int) -> tuple[Scene, list[dict]]:
    """The scene after `k` changes (moved, removed, added in turn, in a seeded order) and
    the record of each: {"action", "labels", "before": [x0, z0, x1, z1] | None,
    "after": ... | None}; a group with no free place to move to, or to add a copy of, is
    removed instead; with more changes than groups, the rest add copies. ValueError when
    the room has no movable furniture, or no place for the copies."""
    if k < 1:
        raise ValueError("--changed needs at least one change")
    rng = np.random.default_rng([seed, 18, k])
    gs = groups(scene)
    if not gs:
        raise ValueError(f"{scene.name} has no movable furniture to change")
    order = [int(i) for i in rng.permutation(len(gs))]
    actions = [ACTIONS[(int(rng.integers(3)) + i) % 3] for i in range(k)]
    current = {i: g for i, g in enumerate(gs)}
    kept = [b for b in scene.boxes if not any(b in g for g in gs)]
    changes: list[dict] = []
    for n, action in enumerate(actions):
        i = order[n % len(gs)]
        if n >= len(gs):  # more changes than groups: the rest are copies added
            action, g = "added", gs[i]
        else:
            g = current[i]
        others = [
            footprint(h) for j, h in current.items() if j != i
        ] + [b.footprint for b in kept if b.obstacle]  # fmt: skip
        bounds = [round(v, 4) for v in footprint(g).bounds]
        labels = sorted(b.label for b in g if b.obstacle)
        # A group that has no free place to go to (a full room) is removed instead.
        if action == "moved":
            off = _place(scene, rng, g, others, 1.2, 4.0)
            if off is not None:
                current[i] = _moved(g, *off)
                after = [round(v, 4) for v in footprint(current[i]).bounds]
                changes.append({"action": action, "labels": labels, "before": bounds,
                                "after": after})  # fmt: skip
                continue
        if action == "added":  # a copy of the group (new labels); the original stays
            off = _place(scene, rng, g, [*others, footprint(g)], 1.5, 6.0)
            if off is not None:
                new = _moved(g, *off, suffix="n" if n < len(gs) else f"n{n}")  # unique labels
                current[len(gs) + n] = new
                after = [round(v, 4) for v in footprint(new).bounds]
                changes.append({"action": action, "before": None, "after": after,
                                "labels": sorted(b.label for b in new if b.obstacle)})  # fmt: skip
                continue
            if n >= len(gs):
                raise ValueError(f"{scene.name}: no free place for {k} changes")
        del current[i]
        changes.append({"action": "removed", "labels": labels, "before": bounds, "after": None})
    # One wall's posters and notices replaced (its texture is drawn again).
    wall = ("wall_north", "wall_west", "wall_south", "wall_east")[int(rng.integers(4))]
    boxes = [replace(b, variant=1) if b.label == wall else b for b in kept]
    for g in current.values():
        boxes += g
    changes.append({"action": "posters_replaced", "labels": [wall], "before": None, "after": None})
    new_scene = replace(scene, boxes=tuple(boxes), name=f"{scene.name}-changed-{k}")
    return new_scene, changes


def changed_places(changes: list[dict]) -> list[np.ndarray]:
    """Plan-view centres (x, z) of every place a change touched, before and after."""
    out = []
    for c in changes:
        for key in ("before", "after"):
            if c.get(key):
                x0, z0, x1, z1 = c[key]
                out.append(np.array([(x0 + x1) / 2, (z0 + z1) / 2]))
    return out


def refresh_walk(scene: Scene, changes: list[dict], rng) -> list[Shot]:
    """The contributor's photos of the changed area in the new state: rings around each
    changed place, looking at it, spread evenly under MAX_PHOTOS."""
    places = changed_places(changes)
    if not places:
        return []
    per = max(6, MAX_PHOTOS // len(places))
    shots: list[Shot] = []
    for p_i, c in enumerate(places):
        ring: list[Shot] = []
        start = rng.uniform(0, 360)
        for s in range(int(360 / RING_STEP_DEG)):
            a = math.radians(start + s * RING_STEP_DEG)
            for r in (2.0, 1.6, 2.4):
                x, z = c[0] + r * math.cos(a), c[1] + r * math.sin(a)
                if free_of_obstacles(scene, x, z, CLEARANCE) and _away_from(scene, x, z):
                    heading = math.degrees(math.atan2(c[1] - z, c[0] - x))
                    y = 1.55 + rng.uniform(-0.1, 0.1)
                    pose = look_pose((x, y, z), heading + rng.uniform(-8, 8),
                                     rng.uniform(-14, -6), rng.uniform(-1.5, 1.5))  # fmt: skip
                    ring.append(Shot(pose, f"refresh-{p_i}"))
                    break
        shots += ring[:per]
    return shots[:MAX_PHOTOS]


def _away_from(scene: Scene, x: float, z: float) -> bool:
    return scene.room.buffer(-0.45).contains(Point(x, z))


__all__ = ["changed_scene", "refresh_walk", "groups", "changed_places"]
