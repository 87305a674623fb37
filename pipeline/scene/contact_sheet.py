"""A contact sheet: a few rendered photos beside the true floor plan with the camera path."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from pipeline.geometry import Pose


def draw_floorplan(
    gt: Path,
    px_per_m: float = 36.0,
    highlight: dict[str, tuple] | None = None,
    level: int | None = None,
) -> np.ndarray:
    """Top view, x to the right and z downwards: the room, the obstacles (grey), every
    camera (dot with a heading tick), and highlighted cameras labelled. A building's plan
    (features with properties.level): one plan per level side by side, or that `level`'s
    alone, with its cameras and its stairs and lift outlined (highlight entries may carry
    a 4th item, their level)."""
    fp = json.loads((gt / "floorplan.geojson").read_text())
    images = json.loads((gt / "images.json").read_text())
    levels = sorted({f["properties"].get("level") for f in fp["features"]} - {None})
    if levels and level is None:
        plans = [draw_floorplan(gt, px_per_m, highlight, k) for k in levels]
        gap = np.full((plans[0].shape[0], 12, 3), 255, np.uint8)
        return np.hstack(
            [p for k, plan in enumerate(plans) for p in ([gap, plan] if k else [plan])]
        )
    connectors = []
    if level is not None:
        connectors = [f for f in fp["features"] if f["properties"]["kind"] in ("stairs", "lift")]
        feats = [f for f in fp["features"] if f["properties"].get("level") == level]
        fp = {**fp, "features": [f for f in feats if f not in connectors]}
        images = [im for im in images if im.get("level", 0) == level]
        highlight = {k: v for k, v in (highlight or {}).items() if len(v) < 4 or v[3] == level}
    boundary = next(f for f in fp["features"] if f["properties"]["kind"] == "boundary")
    xs = [p[0] for p in boundary["geometry"]["coordinates"][0]]
    zs = [p[1] for p in boundary["geometry"]["coordinates"][0]]
    pad = 20
    W = int((max(xs) - min(xs)) * px_per_m) + 2 * pad
    H = int((max(zs) - min(zs)) * px_per_m) + 2 * pad
    img = np.full((H, W, 3), 255, np.uint8)

    def to_px(x, z):
        return int(pad + (x - min(xs)) * px_per_m), int(pad + (z - min(zs)) * px_per_m)

    def poly(coords, color, fill):
        pts = np.array([to_px(x, z) for x, z in coords], np.int32)
        if fill:
            cv2.fillPoly(img, [pts], color)
        else:
            cv2.polylines(img, [pts], True, color, 2)

    for f in fp["features"]:
        if f["properties"]["kind"] == "obstacle":
            poly(f["geometry"]["coordinates"][0], (150, 150, 150), True)
    poly(boundary["geometry"]["coordinates"][0], (0, 0, 0), False)
    for f in connectors:  # the stairs (orange) and the lift (blue) of a building
        pr = f["properties"]
        if level in (pr["level_a"], pr["level_b"]):
            color = (0, 140, 255) if pr["kind"] == "stairs" else (200, 120, 0)
            poly(f["geometry"]["coordinates"][0], color, False)
    if level is not None:
        cv2.putText(img, f"level {level}", (pad, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    # A changed state (pipeline/scene/change.py): where things were, in red; where they
    # are now, outlined in green.
    changes = (
        json.loads((gt / "changes.json").read_text()) if (gt / "changes.json").exists() else []
    )
    for c in changes:
        for key, color in (("before", (40, 40, 220)), ("after", (40, 160, 40))):
            if c.get(key):
                x0, z0, x1, z1 = c[key]
                poly([(x0, z0), (x1, z0), (x1, z1), (x0, z1)], color, False)
    for im in images:
        pose = Pose.from_json(im["cam_from_world"])
        c, d = pose.center, pose.viewing_direction
        p0 = to_px(c[0], c[2])
        p1 = to_px(c[0] + 0.35 * d[0], c[2] + 0.35 * d[2])
        color = {"loop_cw": (200, 80, 0), "loop_ccw": (0, 120, 220), "aisle": (0, 160, 0)}.get(
            im["segment"], (160, 0, 160)
        )
        cv2.line(img, p0, p1, color, 1, cv2.LINE_AA)
        cv2.circle(img, p0, 2, color, -1)
    for label, (x, z, heading, *_) in (highlight or {}).items():
        p0 = to_px(x, z)
        h = np.radians(heading)
        p1 = to_px(x + 0.9 * np.cos(h), z + 0.9 * np.sin(h))
        cv2.arrowedLine(img, p0, p1, (0, 0, 255), 2, cv2.LINE_AA, tipLength=0.3)
        cv2.putText(
            img,
            label,
            (p0[0] + 5, p0[1] - 5),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.5,
            (0, 0, 255),
            1,
            cv2.LINE_AA,
        )
    cv2.putText(img, "x ->", (pad, H - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    cv2.putText(img, "z down", (W - 70, H - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    return img


def write_contact_sheet(
    scene_dir: str | Path, out: str | Path, n: int = 6, thumb_w: int = 320
) -> Path:
    scene_dir, out = Path(scene_dir), Path(out)
    gt = scene_dir / "ground_truth"
    images = json.loads((gt / "images.json").read_text())
    queries = json.loads((gt / "queries.json").read_text())
    picks = [images[int(i)] for i in np.linspace(0, len(images) - 1, n, endpoint=False)]
    for v in ("lighting", "blur"):  # a changed state has neither
        picks += [q for q in queries if q["variant"] == v][:1]
    thumbs, highlight = [], {}
    for k, item in enumerate(picks):
        folder = "queries" if "variant" in item else "images"
        rgb = cv2.imread(str(scene_dir / folder / item["name"]))
        th = cv2.resize(
            rgb, (thumb_w, int(rgb.shape[0] * thumb_w / rgb.shape[1])), interpolation=cv2.INTER_AREA
        )
        label = f"{k + 1}: {item['name']}"
        cv2.rectangle(th, (0, 0), (thumb_w, 22), (0, 0, 0), -1)
        cv2.putText(
            th, label, (5, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA
        )
        thumbs.append(th)
        if "variant" not in item:
            where = (item["position"][0], item["position"][2], item["heading_deg"])
            highlight[str(k + 1)] = (*where, item["level"]) if "level" in item else where
    cols = 4
    while len(thumbs) % cols:  # a short last row is filled with white
        thumbs.append(np.full_like(thumbs[0], 255))
    rows = [np.hstack(thumbs[i : i + cols]) for i in range(0, len(thumbs), cols)]
    grid = np.vstack(rows)
    plan = draw_floorplan(gt, highlight=highlight)
    scale = grid.shape[1] / plan.shape[1]
    plan = cv2.resize(
        plan, (grid.shape[1], int(plan.shape[0] * scale)), interpolation=cv2.INTER_AREA
    )
    sheet = np.vstack([grid, np.full((8, grid.shape[1], 3), 255, np.uint8), plan])
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), sheet)
    return out
