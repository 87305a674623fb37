"""Minimap: a top view (seen from +Y, x to the right, z downwards, as a person looking down
at the floor sees it) with the floor plan, the obstacles, the part of the room no camera saw
(hatched, with a legend strip below the plan), the route, the start with the user's heading
and the destination, as PNG."""

from __future__ import annotations

import io
import math

import numpy as np
from PIL import Image, ImageChops, ImageDraw, ImageFont

FREE = (246, 246, 240)
OUTSIDE = (205, 205, 210)
OBSTACLE = (120, 110, 100)
ROUTE = (20, 110, 230)
START = (30, 170, 60)
GOAL = (220, 40, 40)
# Never seen by a camera (not walkable): a mid grey-blue with darker diagonal hatching,
# unlike the warm free floor, the brown obstacles and the light grey outside.
UNKNOWN = (168, 182, 204)
UNKNOWN_HATCH = (112, 128, 156)
LEGEND_BG = (255, 255, 255)
LEGEND_FONT_PX = 11
LEGEND_SWATCH = 12
# Where a route changes floor (stairs, lift): a purple square, unlike start and goal.
CONNECTOR = (130, 60, 170)
CAPTION_PX = 20
CAPTION_FONT_PX = 12


def _connector_mark(d: ImageDraw.ImageDraw, q, r: int, kind: str) -> None:
    """Where the route changes floor: a CONNECTOR square with the connector's initial."""
    x, y = q
    d.rectangle([x - 1.1 * r, y - 1.1 * r, x + 1.1 * r, y + 1.1 * r], fill=CONNECTOR,
                outline=(0, 0, 0))  # fmt: skip
    font = ImageFont.load_default(size=max(9, int(1.5 * r)))
    d.text((x, y), kind[:1].upper(), fill=(255, 255, 255), font=font, anchor="mm")


def _rings(geom):
    for g in getattr(geom, "geoms", [geom]):
        if g.is_empty:
            continue
        yield np.asarray(g.exterior.coords), [np.asarray(r.coords) for r in g.interiors]


def _hatch(size: tuple[int, int], spacing: int = 8, width: int = 2) -> Image.Image:
    """The unknown area's fill: UNKNOWN with UNKNOWN_HATCH diagonals (down to the right)."""
    w, h = size
    tile = Image.new("RGB", size, UNKNOWN)
    d = ImageDraw.Draw(tile)
    for k in range(-h, w + spacing, spacing):
        d.line([(k, 0), (k + h, h)], fill=UNKNOWN_HATCH, width=width)
    return tile


def _legend_layout(labels: list[str], width: int) -> tuple[list[tuple[int, int]], int]:
    """Where each legend entry goes ((x, y) of its swatch) in a strip `width` wide, wrapped
    onto rows, and the strip's height."""
    font = ImageFont.load_default(size=LEGEND_FONT_PX)
    d = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    pos, x, y = [], 6, 5
    for label in labels:
        w = LEGEND_SWATCH + 4 + int(math.ceil(d.textlength(label, font=font))) + 12
        if x > 6 and x + w > width:
            x, y = 6, y + 18
        pos.append((x, y))
        x += w
    return pos, y + 17


def _draw_legend(img: Image.Image, top: int, entries: list[tuple[str, Image.Image]]) -> None:
    d = ImageDraw.Draw(img)
    font = ImageFont.load_default(size=LEGEND_FONT_PX)
    pos, _ = _legend_layout([label for label, _ in entries], img.width)
    d.rectangle([0, top, img.width, img.height], fill=LEGEND_BG)
    d.line([(0, top), (img.width, top)], fill=(150, 150, 150))
    sw = LEGEND_SWATCH
    for (label, swatch), (x, y) in zip(entries, pos, strict=True):
        img.paste(swatch, (x, top + y))
        d.rectangle([x, top + y, x + sw - 1, top + y + sw - 1], outline=(60, 60, 60))
        d.text((x + sw + 4, top + y - 1), label, fill=(30, 30, 30), font=font)


def _legend_entries() -> list[tuple[str, Image.Image]]:
    sw = (LEGEND_SWATCH, LEGEND_SWATCH)
    return [
        ("free floor", Image.new("RGB", sw, FREE)),
        ("obstacle", Image.new("RGB", sw, OBSTACLE)),
        ("unknown (never seen)", _hatch(sw, spacing=5, width=1)),
    ]


def render_minimap(
    boundary,
    walkable,
    obstacles: list,
    plan_path: np.ndarray | None = None,
    start_heading_deg: float | None = None,
    turning_points: np.ndarray | None = None,
    px_per_m: float = 32.0,
    margin_m: float = 0.6,
    max_px: int = 1600,
    unknown=None,
    ends: tuple[str, str] = ("start", "goal"),
    caption: str | None = None,
) -> bytes:
    """`unknown`: the never-seen area (Polygon or MultiPolygon, may be empty or None),
    drawn hatched in UNKNOWN / UNKNOWN_HATCH with a legend strip under the plan; without
    it the picture is what it always was. On a map of several floors, `ends` says what
    the path's ends are ("start", "goal", or a connector: "stairs", "lift", drawn as a
    CONNECTOR square with its initial) and `caption` is written in a strip below."""
    minx, minz, maxx, maxz = boundary.bounds
    scale = min(px_per_m, max_px / max(maxx - minx + 2 * margin_m, maxz - minz + 2 * margin_m))
    W = int(math.ceil((maxx - minx + 2 * margin_m) * scale))
    H = int(math.ceil((maxz - minz + 2 * margin_m) * scale))
    has_unknown = unknown is not None and not unknown.is_empty
    # The legend gets its own strip below the plan, so it never hides part of the room.
    legend = _legend_entries() if has_unknown else []
    legend_h = _legend_layout([label for label, _ in legend], W)[1] if legend else 0
    caption_h = CAPTION_PX if caption else 0

    def px(xz) -> list[tuple[float, float]]:
        xz = np.asarray(xz, float).reshape(-1, 2)
        return [((x - minx + margin_m) * scale, (z - minz + margin_m) * scale) for x, z in xz]

    img = Image.new("RGB", (W, H + legend_h + caption_h), OUTSIDE)
    d = ImageDraw.Draw(img)
    for ext, holes in _rings(walkable):
        d.polygon(px(ext), fill=FREE)
        for h in holes:
            d.polygon(px(h), fill=OUTSIDE)
    if has_unknown:
        # Through a mask, so that holes in the unknown area (seen islands) stay as they are;
        # one per polygon, so that a polygon inside another's hole is not cut out by it.
        mask = Image.new("L", (W, H), 0)
        for ext, holes in _rings(unknown):
            part = Image.new("L", (W, H), 0)
            md = ImageDraw.Draw(part)
            md.polygon(px(ext), fill=255)
            for h in holes:
                md.polygon(px(h), fill=0)
            mask = ImageChops.lighter(mask, part)
        img.paste(_hatch((W, H)), (0, 0), mask)
    for ob in obstacles:
        for ext, _ in _rings(ob):
            d.polygon(px(ext), fill=OBSTACLE)
    for ext, _ in _rings(boundary):
        d.line(px(ext), fill=(40, 40, 40), width=3)
    r = max(5, int(scale * 0.25))
    if plan_path is not None and len(plan_path) >= 2:
        pts = px(plan_path)
        d.line(pts, fill=ROUTE, width=max(3, int(scale / 8)), joint="curve")
        # Chevrons along the route show the direction of travel.
        P = np.array(pts)
        seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
        along = np.concatenate([[0], np.cumsum(seg)])
        for s in np.arange(2.0 * scale, along[-1] - scale, 2.0 * scale):
            k = min(max(int(np.searchsorted(along, s)), 1), len(P) - 1)
            a, b = P[k - 1], P[k]
            u = (b - a) / (np.linalg.norm(b - a) + 1e-9)
            c = a + u * (s - along[k - 1])
            n = np.array([-u[1], u[0]])
            tri = [
                tuple(c + u * r * 0.9),
                tuple(c - u * r * 0.5 + n * r * 0.7),
                tuple(c - u * r * 0.5 - n * r * 0.7),
            ]
            d.polygon(tri, fill=(255, 255, 255), outline=ROUTE)
        if turning_points is not None:
            for k, q in enumerate(px(turning_points)):
                d.ellipse(
                    [q[0] - r * 0.6, q[1] - r * 0.6, q[0] + r * 0.6, q[1] + r * 0.6],
                    fill=(255, 255, 255),
                    outline=ROUTE,
                    width=2,
                )
                d.text((q[0] + r * 0.7, q[1] - r), str(k + 1), fill=(0, 0, 0))
        s0, g0 = pts[0], pts[-1]
        if ends[0] != "start":
            _connector_mark(d, s0, r, ends[0])
        else:
            d.ellipse([s0[0] - r, s0[1] - r, s0[0] + r, s0[1] + r], fill=START, outline=(0, 0, 0))
        if start_heading_deg is not None and ends[0] == "start":
            h = math.radians(start_heading_deg)
            u = np.array([math.cos(h), math.sin(h)])  # (dx, dz): z is down in the image too
            tip = np.array(s0) + u * r * 3.0
            n = np.array([-u[1], u[0]])
            base = tip - u * r * 1.2
            d.line([s0, tuple(base)], fill=START, width=max(3, r // 2))
            d.polygon(
                [tuple(tip), tuple(base + n * r * 0.8), tuple(base - n * r * 0.8)], fill=START
            )
        if ends[1] != "goal":
            _connector_mark(d, g0, r, ends[1])
        else:  # the destination: a pin
            d.ellipse(
                [g0[0] - r, g0[1] - 2.6 * r, g0[0] + r, g0[1] - 0.6 * r],
                fill=GOAL,
                outline=(0, 0, 0),
            )
            d.polygon(
                [(g0[0] - r * 0.7, g0[1] - 1.2 * r), (g0[0] + r * 0.7, g0[1] - 1.2 * r), g0],
                fill=GOAL,
            )
    if legend:
        _draw_legend(img, H, legend)  # last: covers anything drawn past the plan's edge
    if caption:
        top = H + legend_h
        d.rectangle([0, top, W, top + caption_h], fill=LEGEND_BG)
        font = ImageFont.load_default(size=CAPTION_FONT_PX)
        d.text((6, top + 4), caption, fill=(0, 0, 0), font=font)
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()
