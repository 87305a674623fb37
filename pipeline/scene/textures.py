"""Procedural surface textures for the rendered library.

Every texture is a function of a seeded generator and the surface's size in metres, sampled
at `ppm` pixels per metre, so the same surface looks the same from every camera (what SIFT
needs) and every seed gives other books, posters and signs. Rows run from the top of a
vertical surface downwards; columns run to the right as seen from outside the surface.
"""

from __future__ import annotations

import string

import cv2
import numpy as np

LETTERS = string.ascii_uppercase + string.digits
FONTS = [
    cv2.FONT_HERSHEY_SIMPLEX,
    cv2.FONT_HERSHEY_DUPLEX,
    cv2.FONT_HERSHEY_COMPLEX,
    cv2.FONT_HERSHEY_TRIPLEX,
    cv2.FONT_HERSHEY_PLAIN,
]


def _size(w_m: float, h_m: float, ppm: float) -> tuple[int, int]:
    return max(4, round(w_m * ppm)), max(4, round(h_m * ppm))


def _noise(rng: np.random.Generator, w: int, h: int, cell: float, aniso=(1.0, 1.0)) -> np.ndarray:
    """Smooth value noise in [-1, 1] with features about `cell` pixels large."""
    gw = max(2, int(w / (cell * aniso[0])) + 2)
    gh = max(2, int(h / (cell * aniso[1])) + 2)
    grid = rng.uniform(-1, 1, (gh, gw)).astype(np.float32)
    return cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)


def _hsv(rng, s=(0.3, 0.9), v=(0.3, 0.9)) -> tuple[int, int, int]:
    hsv = np.uint8([[[rng.integers(0, 180), rng.uniform(*s) * 255, rng.uniform(*v) * 255]]])
    return tuple(int(c) for c in cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0])


def _word(rng, lo=3, hi=9) -> str:
    return "".join(rng.choice(list(LETTERS), rng.integers(lo, hi + 1)))


def _text(img, rng, x, y, scale, color, thickness=1, words=1):
    cv2.putText(
        img,
        " ".join(_word(rng) for _ in range(words)),
        (int(x), int(y)),
        FONTS[rng.integers(len(FONTS))],
        scale,
        color,
        thickness,
        cv2.LINE_AA,
    )


def _contrast(c, amount=1.0):
    """Black or white, whichever stands out on colour c."""
    return (20, 20, 20) if sum(c) > 380 else (235, 235, 235)


def plain(rng, w_m, h_m, ppm, color, grain=6.0, cell_m=0.05) -> np.ndarray:
    w, h = _size(w_m, h_m, ppm)
    img = np.empty((h, w, 3), np.float32)
    img[:] = color
    img += grain * _noise(rng, w, h, cell_m * ppm)[..., None]
    return np.clip(img, 0, 255).astype(np.uint8)


def wood(rng, w_m, h_m, ppm, vertical_grain=False) -> np.ndarray:
    w, h = _size(w_m, h_m, ppm)
    base = np.array(_hsv(rng, s=(0.35, 0.6), v=(0.35, 0.6)), np.float32)
    base = 0.5 * base + 0.5 * np.array([130, 90, 55], np.float32)
    aniso = (0.08, 2.0) if vertical_grain else (2.0, 0.08)
    grain = _noise(rng, w, h, 0.2 * ppm, aniso) * 18 + _noise(rng, w, h, 0.03 * ppm) * 6
    img = base + grain[..., None]
    return np.clip(img, 0, 255).astype(np.uint8)


def books(rng, w_m, h_m, ppm) -> np.ndarray:
    """A bookcase front: shelf boards and rows of spines with titles and bands."""
    img = wood(rng, w_m, h_m, ppm).astype(np.uint8)
    w, h = img.shape[1], img.shape[0]
    level = 0.38 * ppm
    board = max(2, int(0.03 * ppm))
    side = max(2, int(0.03 * ppm))
    top = int(0.04 * ppm)
    y = top
    while y + level <= h + 1:
        bottom = int(min(h - board, y + level))
        cv2.rectangle(img, (0, bottom), (w, bottom + board), (92, 62, 38), -1)
        x = side
        while x < w - side:
            bw = int(rng.uniform(0.018, 0.06) * ppm)
            if x + bw > w - side:
                break
            if rng.random() < 0.04:  # a gap on the shelf
                x += int(rng.uniform(0.05, 0.15) * ppm)
                continue
            bh = int(rng.uniform(0.6, 0.95) * (bottom - y))
            color = _hsv(rng)
            cv2.rectangle(img, (x, bottom - bh), (x + bw - 1, bottom - 1), color, -1)
            for _ in range(rng.integers(0, 3)):
                by = bottom - int(rng.uniform(0.1, 0.9) * bh)
                band = _hsv(rng, s=(0.0, 0.6), v=(0.6, 1.0))
                cv2.rectangle(img, (x, by), (x + bw - 1, by + max(1, bh // 18)), band, -1)
            if bw > 0.022 * ppm and rng.random() < 0.8:
                # Titles run up the spine: draw horizontally on a patch, then rotate it in.
                patch = np.zeros((bw, bh, 3), np.uint8)
                patch[:] = color
                scale = bw / 34.0
                _text(patch, rng, bh * 0.08, bw * 0.72, scale, _contrast(color), max(1, bw // 16))
                patch = cv2.rotate(patch, cv2.ROTATE_90_COUNTERCLOCKWISE)
                img[bottom - bh : bottom, x : x + bw] = patch[:bh, :bw]
            cv2.line(img, (x + bw - 1, bottom - bh), (x + bw - 1, bottom - 1), (25, 20, 15), 1)
            x += bw
        y = bottom + board
    cv2.rectangle(img, (0, 0), (side, h), (92, 62, 38), -1)
    cv2.rectangle(img, (w - side, 0), (w, h), (92, 62, 38), -1)
    return img


def poster(rng, w_m, h_m, ppm) -> np.ndarray:
    w, h = _size(w_m, h_m, ppm)
    img = np.empty((h, w, 3), np.uint8)
    img[:] = _hsv(rng, s=(0.1, 0.8), v=(0.5, 1.0))
    for _ in range(rng.integers(4, 9)):
        c = _hsv(rng, s=(0.4, 1.0), v=(0.2, 1.0))
        kind = rng.integers(3)
        x0, y0 = rng.integers(0, w), rng.integers(0, h)
        if kind == 0:
            x1, y1 = x0 + rng.integers(w // 8, w // 2), y0 + rng.integers(h // 8, h // 2)
            cv2.rectangle(img, (int(x0), int(y0)), (int(x1), int(y1)), c, -1)
        elif kind == 1:
            cv2.circle(img, (int(x0), int(y0)), int(rng.integers(w // 12, w // 4)), c, -1)
        else:
            pts = rng.integers(0, [w, h], (3, 2)).astype(np.int32)
            cv2.fillPoly(img, [pts], c)
    ink = _contrast(tuple(int(v) for v in img[h // 10, w // 2]))
    _text(img, rng, w * 0.06, h * 0.14, w / 170.0, ink, max(1, w // 60), words=2)
    for k in range(rng.integers(2, 5)):
        _text(img, rng, w * 0.06, h * (0.7 + 0.07 * k), w / 420.0, ink, 1, words=3)
    cv2.rectangle(img, (0, 0), (w - 1, h - 1), (30, 30, 30), max(2, int(0.015 * ppm)))
    return img


def sign(rng, w_m, h_m, ppm) -> np.ndarray:
    w, h = _size(w_m, h_m, ppm)
    img = np.empty((h, w, 3), np.uint8)
    bg = _hsv(rng, s=(0.5, 1.0), v=(0.3, 0.8))
    img[:] = bg
    ink = _contrast(bg)
    _text(img, rng, w * 0.07, h * 0.62, h / 40.0, ink, max(1, h // 14))
    cv2.rectangle(img, (0, 0), (w - 1, h - 1), ink, max(1, h // 20))
    return img


def paste(dst: np.ndarray, src: np.ndarray, x: int, y: int) -> None:
    """Paste src with its top-left corner at column x, row y (clipped)."""
    h, w = src.shape[:2]
    x0, y0 = max(0, x), max(0, y)
    x1, y1 = min(dst.shape[1], x + w), min(dst.shape[0], y + h)
    if x1 > x0 and y1 > y0:
        dst[y0:y1, x0:x1] = src[y0 - y : y1 - y, x0 - x : x1 - x]


def wall(rng, w_m, h_m, ppm, blank_spans=()) -> np.ndarray:
    """Painted plaster with a skirting board, posters, framed pictures and signs, leaving
    `blank_spans` ((start_m, end_m) along the wall) bare."""
    color = _hsv(rng, s=(0.05, 0.25), v=(0.75, 0.92))
    img = plain(rng, w_m, h_m, ppm, color, grain=3.0, cell_m=0.3)
    h = img.shape[0]
    skirting = int(0.12 * ppm)
    img[h - skirting :] = np.clip(np.array(color) * 0.55, 0, 255).astype(np.uint8)
    rail = int(0.9 * ppm)  # a chair rail at 0.9 m keeps even bare stretches from being flat
    x = rng.uniform(0.3, 0.8)
    while x < w_m - 0.8:
        pw, ph = rng.uniform(0.5, 1.0), rng.uniform(0.6, 1.1)
        if x + pw > w_m - 0.2:
            break
        if any(a - 0.1 < x + pw and x < b + 0.1 for a, b in blank_spans):
            x += 0.2
            continue
        art = poster(rng, pw, ph, ppm) if rng.random() < 0.75 else sign(rng, pw, 0.25, ppm)
        top = rng.uniform(0.6, 1.4) if art.shape[0] > 0.3 * ppm else rng.uniform(0.5, 1.0)
        paste(img, art, int(x * ppm), int(top * ppm))
        x += pw
        gap = rng.uniform(0.15, 0.7)
        # Between the posters: notices, room signs and switches, as on a real wall. Without
        # them three photos taken 15 degrees apart near a wall shared only bare paint, and an
        # incremental mapper could not carry the model round a corner (full-1, generator 1).
        k = x + 0.05
        while k < x + gap - 0.2 and not any(
            a - 0.1 < k + 0.2 and k < b + 0.1 for a, b in blank_spans
        ):
            nw = rng.uniform(0.1, min(0.3, x + gap - k - 0.05))
            item = (
                sign(rng, nw, rng.uniform(0.08, 0.15), ppm)
                if rng.random() < 0.5
                else poster(rng, nw, rng.uniform(0.12, 0.3), ppm)
            )
            paste(img, item, int(k * ppm), int(rng.uniform(0.8, 1.9) * ppm))
            k += nw + rng.uniform(0.05, 0.2)
        x += gap
    img[h - rail : h - rail + max(2, int(0.03 * ppm))] = (np.array(color) * 0.75).astype(np.uint8)
    return img


def floor(rng, w_m, h_m, ppm, rgb=(172, 165, 152)) -> np.ndarray:
    """Large tiles (pale by default), faint grout and a little speckle: low contrast on
    purpose."""
    w, h = _size(w_m, h_m, ppm)
    base = np.array(rgb, np.float32)
    img = np.empty((h, w, 3), np.float32)
    img[:] = base
    tile = 0.6 * ppm
    ny, nx = int(h / tile) + 1, int(w / tile) + 1
    shade = rng.uniform(-5, 5, (ny, nx)).astype(np.float32)
    img += cv2.resize(shade, (nx * int(tile), ny * int(tile)), interpolation=cv2.INTER_NEAREST)[
        :h, :w, None
    ]
    img += 3.0 * _noise(rng, w, h, 0.02 * ppm)[..., None]
    grout = max(1, int(0.008 * ppm))
    for k in range(nx + 1):
        img[:, int(k * tile) : int(k * tile) + grout] -= 10
    for k in range(ny + 1):
        img[int(k * tile) : int(k * tile) + grout] -= 10
    return np.clip(img, 0, 255).astype(np.uint8)


def ceiling(rng, w_m, h_m, ppm, lights_m=()) -> np.ndarray:
    img = plain(rng, w_m, h_m, ppm, (228, 228, 224), grain=2.0, cell_m=0.2).astype(np.float32)
    step = int(0.6 * ppm)
    img[:, ::step] -= 25
    img[::step] -= 25
    for x, z in lights_m:
        x0, z0 = int((x - 0.3) * ppm), int((z - 0.6) * ppm)
        img[max(0, z0) : z0 + int(1.2 * ppm), max(0, x0) : x0 + int(0.6 * ppm)] = 252
    return np.clip(img, 0, 255).astype(np.uint8)


def cabinet(rng, w_m, h_m, ppm) -> np.ndarray:
    """Drawers with handles and labelled card holders."""
    color = _hsv(rng, s=(0.05, 0.4), v=(0.45, 0.8))
    img = plain(rng, w_m, h_m, ppm, color, grain=4.0)
    w, h = img.shape[1], img.shape[0]
    cols = max(1, round(w_m / 0.45))
    rows = max(2, round(h_m / 0.3))
    dw, dh = w / cols, h / rows
    for i in range(cols):
        for j in range(rows):
            x0, y0 = int(i * dw), int(j * dh)
            cv2.rectangle(
                img, (x0 + 2, y0 + 2), (int(x0 + dw) - 3, int(y0 + dh) - 3), (40, 40, 40), 2
            )
            cx = int(x0 + dw / 2)
            cv2.rectangle(
                img,
                (cx - int(dw * 0.2), int(y0 + dh * 0.62)),
                (cx + int(dw * 0.2), int(y0 + dh * 0.7)),
                (60, 60, 60),
                -1,
            )
            label = np.full((max(4, int(dh * 0.25)), max(4, int(dw * 0.45)), 3), 240, np.uint8)
            _text(label, rng, 2, label.shape[0] * 0.75, label.shape[0] / 34.0, (20, 20, 20), 1)
            paste(img, label, cx - label.shape[1] // 2, int(y0 + dh * 0.18))
    return img


def concrete(rng, w_m, h_m, ppm, with_sign=True) -> np.ndarray:
    img = plain(rng, w_m, h_m, ppm, (150, 150, 146), grain=14.0, cell_m=0.04)
    if with_sign:
        art = poster(rng, w_m * 0.8, min(0.7, h_m * 0.3), ppm)
        paste(img, art, int(w_m * 0.1 * ppm), int(rng.uniform(0.9, 1.4) * ppm))
    return img


def fabric(rng, w_m, h_m, ppm) -> np.ndarray:
    img = plain(rng, w_m, h_m, ppm, _hsv(rng, s=(0.4, 0.8), v=(0.3, 0.6)), grain=10.0, cell_m=0.01)
    return img


def mip_pyramid(img: np.ndarray, levels: int = 7) -> list[np.ndarray]:
    """Successive halvings, so distant surfaces are sampled without aliasing noise."""
    out = [img]
    while len(out) < levels and min(out[-1].shape[:2]) >= 8:
        out.append(cv2.pyrDown(out[-1]))
    return out
