"""A ray-casting renderer for box scenes (open3d's Embree ray casting, CPU).

Per pixel: cast a ray through the lens model (SIMPLE_RADIAL, inverted), find the face it
hits, sample that face's texture from the mip level that matches the pixel's footprint
(no aliasing noise on distant surfaces), shade it with Lambert lighting from the ceiling
lamps plus ambient light, and average 2x2 sub-pixel samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from pipeline.geometry import Pose
from pipeline.scene import textures as tx
from pipeline.scene.layout import FACES, NORMALS, Box, Scene, face_frame

PPM = 220.0  # texture pixels per metre: finer than a photo's pixel at 1 m
LPM = 10.0  # light-map samples per metre


@dataclass(frozen=True)
class Camera:
    """COLMAP SIMPLE_RADIAL: params f, cx, cy, k; pixel centres at +0.5."""

    width: int
    height: int
    f: float
    k: float = 0.0

    @property
    def cx(self) -> float:
        return self.width / 2.0

    @property
    def cy(self) -> float:
        return self.height / 2.0

    @property
    def params(self) -> list[float]:
        return [self.f, self.cx, self.cy, self.k]

    def undistort_normalized(self, xd: np.ndarray, yd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Invert x_d = x_u (1 + k r_u^2) by fixed-point iteration (k is small)."""
        xu, yu = xd.copy(), yd.copy()
        for _ in range(20):
            r2 = xu * xu + yu * yu
            s = 1.0 + self.k * r2
            xu, yu = xd / s, yd / s
        return xu, yu

    def project(self, pts_cam: np.ndarray) -> np.ndarray:
        x, y = pts_cam[:, 0] / pts_cam[:, 2], pts_cam[:, 1] / pts_cam[:, 2]
        s = 1.0 + self.k * (x * x + y * y)
        return np.stack([self.f * x * s + self.cx, self.f * y * s + self.cy], axis=1)


@dataclass(frozen=True)
class Lighting:
    gain: float = 1.0
    ambient: float = 0.62
    lamp: float = 0.55
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    lamps_off: tuple[int, ...] = ()


def _material(
    rng, name: str, b: Box, face: str, w_m: float, h_m: float, scene: Scene
) -> np.ndarray:
    if name == "books":
        return tx.books(rng, w_m, h_m, PPM)
    if name == "wall":
        spans = [(a, c) for label, a, c in scene.blank_spans if label == b.label]
        return tx.wall(rng, w_m, h_m, PPM, spans)
    if name == "floor":
        return tx.floor(rng, w_m, h_m, PPM * 0.6, scene.floor_rgb)
    if name == "ceiling":
        lights = scene.lights
        if scene.floors > 1:  # a building: the lamps of this box's storey only
            lights = [p for p in lights if scene.level_of(p[1]) == b.level]
        lamps = [(x - b.min[0], z - b.min[2]) for x, _, z in lights]
        return tx.ceiling(rng, w_m, h_m, PPM * 0.4, lamps)
    if name == "lift_door":
        return _lift_door(rng, w_m, h_m, b.level)
    if name == "stone":
        return tx.plain(rng, w_m, h_m, PPM, (158, 153, 144), grain=12.0, cell_m=0.03)
    if name == "plaster":
        return tx.plain(rng, w_m, h_m, PPM, (214, 211, 204), grain=4.0)
    if name == "wood":
        return tx.wood(rng, w_m, h_m, PPM, vertical_grain=face not in ("py", "ny"))
    if name == "shelf_end":
        if face in ("py", "ny"):
            return tx.wood(rng, w_m, h_m, PPM)
        img = tx.wood(rng, w_m, h_m, PPM, vertical_grain=True)
        plate = tx.sign(rng, w_m * 0.8, 0.22, PPM)
        tx.paste(img, plate, int(w_m * 0.1 * PPM), int(0.25 * PPM))
        tx.paste(img, tx.poster(rng, w_m * 0.8, 0.5, PPM), int(w_m * 0.1 * PPM), int(0.7 * PPM))
        return img
    if name == "cabinet":
        return tx.cabinet(rng, w_m, h_m, PPM)
    if name == "concrete":
        return tx.concrete(rng, w_m, h_m, PPM, with_sign=face not in ("py", "ny"))
    if name == "fabric":
        return tx.fabric(rng, w_m, h_m, PPM)
    if name == "metal":
        return tx.plain(rng, w_m, h_m, PPM, (55, 55, 60), grain=4.0)
    if name == "painted":
        return tx.plain(rng, w_m, h_m, PPM, tx._hsv(rng, s=(0.05, 0.3), v=(0.5, 0.8)), grain=5.0)
    return tx.plain(rng, w_m, h_m, PPM, (128, 128, 128))


def _lift_door(rng, w_m: float, h_m: float, level: int) -> np.ndarray:
    """A lift's front: brushed steel doors (two leaves, 0.9 m x 2.1 m) in a dark frame, the
    floor's number above them and a call-button panel beside them."""
    img = tx.plain(rng, w_m, h_m, PPM, (120, 122, 126), grain=6.0)
    ppm = PPM
    h, w = img.shape[:2]
    dw, dh = int(0.9 * ppm), int(2.1 * ppm)
    x0 = (w - dw) // 2
    y0 = h - dh
    frame = int(0.08 * ppm)
    cv2.rectangle(img, (x0 - frame, y0 - frame), (x0 + dw + frame, h - 1), (45, 45, 50), -1)
    leaf = tx.plain(rng, 0.9, 2.1, ppm, (178, 180, 184), grain=10.0, cell_m=0.01)
    leaf = cv2.resize(leaf, (dw, dh))
    img[y0:h, x0 : x0 + dw] = leaf
    cv2.line(img, (x0 + dw // 2, y0), (x0 + dw // 2, h - 1), (60, 60, 64), max(2, int(0.01 * ppm)))
    # The floor number over the doors.
    sx0, sy0 = x0 + dw // 2 - int(0.2 * ppm), y0 - frame - int(0.35 * ppm)
    if sy0 > 0:
        cv2.rectangle(
            img, (sx0, sy0), (sx0 + int(0.4 * ppm), sy0 + int(0.28 * ppm)), (20, 20, 24), -1
        )
        cv2.putText(img, str(level), (sx0 + int(0.12 * ppm), sy0 + int(0.24 * ppm)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.011 * ppm, (255, 170, 40), max(2, int(0.012 * ppm)),
                    cv2.LINE_AA)  # fmt: skip
    # The call buttons beside the doors.
    bx, by = x0 + dw + frame + int(0.08 * ppm), h - int(1.2 * ppm)
    if bx + int(0.12 * ppm) < w:
        cv2.rectangle(img, (bx, by), (bx + int(0.12 * ppm), by + int(0.25 * ppm)), (70, 70, 74), -1)
        for j in range(2):
            c = (bx + int(0.06 * ppm), by + int((0.07 + 0.11 * j) * ppm))
            cv2.circle(img, c, int(0.03 * ppm), (230, 230, 210), -1)
    return img


def _sample(img: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    """Bilinear lookup of N points; remap wants 2-D maps under 32767 a side."""
    n = len(mx)
    cols = 4096
    rows = -(-n // cols)
    pad = rows * cols - n
    mx = np.pad(mx, (0, pad)).reshape(rows, cols)
    my = np.pad(my, (0, pad)).reshape(rows, cols)
    out = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(n + pad, -1)[:n].squeeze(-1) if out.ndim == 2 else out.reshape(-1, 3)[:n]


class Renderer:
    """Holds the scene's textures and ray-casting structure; render() is per view."""

    def __init__(self, scene: Scene, seed: int, ss: int = 2):
        self.scene, self.ss = scene, ss
        verts, tris = [], []
        self.origin, self.u, self.v, self.normal, self.ppm, self.tex = [], [], [], [], [], []
        self.size = []
        self._ray_cache: dict = {}
        self._light_cache: dict = {}
        for b in scene.boxes:
            for fi, face in enumerate(FACES):
                name = b.faces.get(face, b.default)
                origin, u, v, w_m, h_m = face_frame(b, face)
                n = np.array(NORMALS[face], float)
                # Seeded per box label and face, not position: a moved chair keeps its look.
                key = [seed, *b.label.encode(), fi] + ([1000 + b.variant] if b.variant else [])
                rng = np.random.default_rng(key)
                if name in ("wall", "ceiling", "floor") or self._visible_face(b, face, scene):
                    img = _material(rng, name, b, face, w_m, h_m, scene)
                else:
                    img = np.full((4, 4, 3), 100, np.uint8)
                # Two triangles spanning the face.
                c = [origin, origin + u * w_m, origin + u * w_m + v * h_m, origin + v * h_m]
                k = len(verts)
                verts += c
                # Winding chosen so the triangle normal is the outward normal.
                t1, t2 = (k, k + 1, k + 2), (k, k + 2, k + 3)
                if np.dot(np.cross(c[1] - c[0], c[2] - c[0]), n) < 0:
                    t1, t2 = (k, k + 2, k + 1), (k, k + 3, k + 2)
                tris += [t1, t2]
                self.origin.append(origin)
                self.u.append(u)
                self.v.append(v)
                self.normal.append(n)
                self.ppm.append(img.shape[1] / max(w_m, 1e-6))
                self.size.append((w_m, h_m))
                self.tex.append(tx.mip_pyramid(img))
        self.origin = np.array(self.origin)
        self.u, self.v = np.array(self.u), np.array(self.v)
        self.normal, self.ppm = np.array(self.normal), np.array(self.ppm)
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(np.array(verts, np.float32))
        mesh.triangle.indices = o3d.core.Tensor(np.array(tris, np.int32))
        self.rc = o3d.t.geometry.RaycastingScene()
        self.rc.add_triangles(mesh)
        self.lamps = np.array(scene.lights, float)

    @staticmethod
    def _visible_face(b: Box, face: str, scene: Scene) -> bool:
        # A face flush with the floor, ceiling or a wall is never seen: skip its texture.
        lo, hi = b.min, b.max
        if face == "ny" and lo[1] in scene.levels[1:]:
            return False  # standing on an upper floor
        return not (
            (face == "ny" and lo[1] <= 0.0)
            or (face == "py" and hi[1] >= scene.height)
            or (face == "nx" and lo[0] <= 0.0)
            or (face == "px" and hi[0] >= scene.width)
            or (face == "nz" and lo[2] <= 0.0)
            or (face == "pz" and hi[2] >= scene.depth)
        )

    def _camera_rays(self, cam: Camera) -> np.ndarray:
        """Unit ray directions in the camera frame, one per sub-pixel sample (cached)."""
        if cam not in self._ray_cache:
            s = self.ss
            xs = (np.arange(cam.width * s) + 0.5) / s
            ys = (np.arange(cam.height * s) + 0.5) / s
            X, Y = np.meshgrid(xs, ys)
            xu, yu = cam.undistort_normalized((X - cam.cx) / cam.f, (Y - cam.cy) / cam.f)
            d = np.stack([xu, yu, np.ones_like(xu)], -1).reshape(-1, 3)
            self._ray_cache[cam] = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
        return self._ray_cache[cam]

    def rays(self, cam: Camera, pose: Pose) -> np.ndarray:
        d_world = self._camera_rays(cam) @ pose.R.astype(np.float32)  # R^T d for row vectors
        o = np.broadcast_to(pose.center.astype(np.float32), d_world.shape)
        return np.concatenate([o, d_world], axis=1)

    def _lightmaps(self, light: Lighting) -> list[np.ndarray]:
        """Per face, the Lambert shading on a 10 cm grid: lighting is smooth on a plane, so
        it is computed once per lighting, not per pixel."""
        if light not in self._light_cache:
            maps = []
            for origin, u, v, n, (w_m, h_m) in zip(
                self.origin, self.u, self.v, self.normal, self.size, strict=True
            ):
                gw, gh = int(w_m * LPM) + 2, int(h_m * LPM) + 2
                a, b = np.meshgrid((np.arange(gw) + 0.5) / LPM, (np.arange(gh) + 0.5) / LPM)
                p = origin + a[..., None] * u + b[..., None] * v
                shade = np.full(a.shape, light.ambient)
                # A building: a lamp lights its own storey only (no shadows are cast, so
                # the slabs would not stop it).
                levels = None if self.scene.floors == 1 else self._point_levels(p)
                for i, lamp in enumerate(self.lamps):
                    if i in light.lamps_off:
                        continue
                    L = lamp - p
                    dist = np.linalg.norm(L, axis=-1)
                    lam = np.maximum(0.0, (L @ n) / np.maximum(dist, 1e-6))
                    if levels is not None:
                        lam = lam * (levels == self.scene.level_of(lamp[1]))
                    shade += light.lamp * lam / (1.0 + (dist / 3.0) ** 2)
                maps.append((shade * light.gain).astype(np.float32))
            self._light_cache[light] = maps
        return self._light_cache[light]

    def _point_levels(self, p: np.ndarray) -> np.ndarray:
        """The storey of each point (its y): a face at a floor's height is that floor's."""
        lv = np.asarray(self.scene.levels)
        return np.clip(np.searchsorted(lv, p[..., 1] + 1e-6, side="right") - 1, 0, None)

    def render(self, cam: Camera, pose: Pose, light: Lighting = Lighting()) -> np.ndarray:
        """An RGB uint8 image of the view."""
        rays = self.rays(cam, pose)
        hit = self.rc.cast_rays(o3d.core.Tensor(rays))
        t = hit["t_hit"].numpy().astype(np.float64)
        prim = hit["primitive_ids"].numpy().astype(np.int64)
        ok = np.isfinite(t)
        face = np.where(ok, prim // 2, 0)
        t = np.where(ok, t, 0.0)
        d = rays[:, 3:].astype(np.float64)
        p = rays[:, :3] + d * t[:, None]
        rel = p - self.origin[face]
        ppm = self.ppm[face]
        col = np.einsum("ij,ij->i", rel, self.u[face]) * ppm
        row = np.einsum("ij,ij->i", rel, self.v[face]) * ppm
        n = self.normal[face]
        cos = np.abs(np.einsum("ij,ij->i", d, n))
        # Texels per sub-pixel sample: distance x angular size / obliquity.
        footprint = t / (cam.f * self.ss) / np.maximum(cos, 0.25) * ppm
        level = np.clip(np.floor(np.log2(np.maximum(footprint, 1.0))), 0, 6).astype(np.int64)
        albedo = np.zeros((len(t), 3), np.float32)
        shade = np.zeros(len(t), np.float32)
        lightmaps = self._lightmaps(light)
        key = face * 8 + level
        order = np.argsort(key, kind="stable")
        keys, starts = np.unique(key[order], return_index=True)
        ends = np.append(starts[1:], len(order))
        for k, a, b in zip(keys, starts, ends, strict=True):
            idx = order[a:b]
            pyr = self.tex[k // 8]
            lv = min(int(k % 8), len(pyr) - 1)
            img = pyr[lv]
            scale = 0.5**lv
            mx = np.clip(col[idx] * scale - 0.5, 0, img.shape[1] - 1).astype(np.float32)
            my = np.clip(row[idx] * scale - 0.5, 0, img.shape[0] - 1).astype(np.float32)
            albedo[idx] = _sample(img, mx, my)
            lm = lightmaps[k // 8]
            f = LPM / ppm[idx]
            lx = np.clip(col[idx] * f - 0.5, 0, lm.shape[1] - 1).astype(np.float32)
            ly = np.clip(row[idx] * f - 0.5, 0, lm.shape[0] - 1).astype(np.float32)
            shade[idx] = _sample(lm, lx, ly)
        rgb = albedo * shade[:, None] * np.array(light.tint, np.float32)
        rgb[~ok] = 0
        s = self.ss
        img = rgb.reshape(cam.height, s, cam.width, s, 3).mean(axis=(1, 3))
        return np.clip(img, 0, 255).astype(np.uint8)
