"""Absolute pose from 2D-3D correspondences (pycolmap: LO-RANSAC, then refinement), the
choice of the query camera, and the acceptance test."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pycolmap

from pipeline.geometry import Pose
from pipeline.localization.query import FocalPrior, focal_plausible

# A map camera is taken as the query's camera when its focal length, scaled to the query's
# size, is within this of the EXIF prior: same phone, and the map's calibration (refined by
# bundle adjustment, with distortion) is better than EXIF's rounded millimetres.
SAME_CAMERA_TOLERANCE = 0.05
# Inliers a focal-length estimate must rest on before it is trusted over the map's camera.
MIN_INLIERS_FOCAL = 100
EXIF_REFINE_RANGE = 0.25
# Without EXIF, the estimated focal length is taken over the map camera's only when it cuts
# the truncated reprojection cost to this share. A free focal length always fits a little
# better, and facing a flat wall it trades focal length for distance: on the virtual
# gallery, rgb_00481 (the map's phone) once got a focal length that put it 1.07 m too far
# with as many inliers. Its cost there is 0.98 of the map camera's; queries from other
# phones (880 and 1260 px against the map's 1371) reach 0.36-0.55.
FOCAL_COST_GAIN = 0.9


@dataclass(frozen=True)
class PoseOptions:
    ransac_max_error_px: float = 6.0  # at the resized query's scale; scaled to the original
    # Measured on the rendered scenes: photos of an unmapped room reach 6-8 inliers at a
    # ratio below 0.1; true poses of hard positives (novel views) 20+ at 0.3+.
    min_inliers: int = 15
    min_inlier_ratio: float = 0.2
    # Pose sanity: the camera must stand inside the map's points' box grown by this (plan)
    # and within this of the height band of the map's own photos.
    bounds_margin_m: float = 1.0
    height_margin_m: float = 1.0
    # Without EXIF the focal length is estimated with the pose, and facing a flat wall the
    # two trade against each other: a pose is accepted only when it is well determined.
    # An estimated focal length is determined when the poses fitted with it held
    # `focal_bracket` lower or higher cost more than `bracket_cost` times as much, or stand
    # within `agree_rel` of the median distance from the camera to its inliers (3% of
    # 5 m: 15 cm) (`unsettled`); otherwise the answer is "not found". (The map camera
    # taken without EXIF is the assumption that the mapping phone took the photo:
    # FOCAL_COST_GAIN.) Cost ratios measured: a synthetic flat wall 1.00; the gallery's
    # rgb_00481 when it once stood 1.07 m off, 0.98 (map camera against the estimate);
    # the gallery's true poses from other phones 1.24-1.27; a synthetic room 2-8 m deep, 13.
    agree_rel: float = 0.03
    focal_bracket: float = 0.15
    bracket_cost: float = 1.1


@dataclass
class CameraHypothesis:
    camera: pycolmap.Camera
    estimate_focal: bool
    source: str  # "map", "exif", "estimated"
    # For an estimate that refines an EXIF prior: how far it may move from it.
    prior_focal: float | None = None


@dataclass
class PoseResult:
    pose: Pose
    inliers: int
    correspondences: int
    focal_px: float
    focal_source: str
    inlier_mask: np.ndarray = field(repr=False)
    camera: pycolmap.Camera | None = field(default=None, repr=False)

    @property
    def inlier_ratio(self) -> float:
        return self.inliers / max(self.correspondences, 1)


def _scaled_map_camera(cam: dict, width: int, height: int) -> pycolmap.Camera | None:
    """The map camera rescaled to the query's size, if the aspect ratio agrees."""
    if abs(cam["width"] / cam["height"] - width / height) > 0.01:
        return None
    c = pycolmap.Camera.create_from_model_name(1, cam["model"], 1.0, cam["width"], cam["height"])
    c.params = cam["params"]
    if (cam["width"], cam["height"]) != (width, height):
        c.rescale(width, height)
    return c


def camera_hypotheses(
    prior: FocalPrior, width: int, height: int, map_cameras: list[dict]
) -> list[CameraHypothesis]:
    """Which cameras to try for a query, best first."""
    scaled = [c for c in (_scaled_map_camera(m, width, height) for m in map_cameras) if c]
    if prior.focal_px is not None:
        for c in scaled:
            if abs(c.mean_focal_length() / prior.focal_px - 1.0) <= SAME_CAMERA_TOLERANCE:
                return [CameraHypothesis(c, False, "map")]
        cam = pycolmap.Camera.create_from_model_name(
            1, "SIMPLE_RADIAL", prior.focal_px, width, height
        )
        # Another phone: EXIF's 35 mm equivalent is rounded to a millimetre (a few percent),
        # so the focal length is also refined, within EXIF_REFINE_RANGE of the prior.
        refine = pycolmap.Camera.create_from_model_name(
            1, "SIMPLE_RADIAL", prior.focal_px, width, height
        )
        return [
            CameraHypothesis(cam, False, "exif"),
            CameraHypothesis(refine, True, "exif_refined", prior_focal=prior.focal_px),
        ]
    # No EXIF: the map's own camera (same phone is the common case) and an estimate.
    hyps = [CameraHypothesis(c, False, "map") for c in scaled]
    guess = pycolmap.Camera.create_from_model_name(
        1, "SIMPLE_PINHOLE", 1.2 * max(width, height), width, height
    )
    hyps.append(CameraHypothesis(guess, True, "estimated"))
    return hyps


def estimate_pose(
    points2D: np.ndarray,
    points3D: np.ndarray,
    hyp: CameraHypothesis,
    opts: PoseOptions,
    scale: float,
) -> PoseResult | None:
    if len(points2D) < 6:
        return None
    # A copy: the estimator writes the refined focal length into the camera it is given.
    src = hyp.camera
    camera = pycolmap.Camera.create_from_model_name(1, src.model.name, 1.0, src.width, src.height)
    camera.params = src.params
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.estimate_focal_length = hyp.estimate_focal
    est.ransac.max_error = opts.ransac_max_error_px * max(scale, 1.0)
    est.ransac.min_inlier_ratio = 0.05
    est.ransac.max_num_trials = 2000
    est.ransac.random_seed = 0  # the same photo gives the same answer
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.refine_focal_length = hyp.estimate_focal
    ref.refine_extra_params = False
    ret = pycolmap.estimate_and_refine_absolute_pose(
        np.ascontiguousarray(points2D, dtype=np.float64),
        np.ascontiguousarray(points3D, dtype=np.float64),
        camera,
        est,
        ref,
    )
    if ret is None:
        return None
    m = ret["cam_from_world"].matrix()
    return PoseResult(
        pose=Pose(np.array(m[:, :3]), np.array(m[:, 3])),
        inliers=int(ret["num_inliers"]),
        correspondences=len(points2D),
        focal_px=float(camera.mean_focal_length()),
        focal_source=hyp.source,
        inlier_mask=np.asarray(ret["inlier_mask"], dtype=bool),
        camera=camera,
    )


def _apart(a: PoseResult, b: PoseResult, points3D: np.ndarray) -> float:
    """How far apart two poses' centres are, as a share of the median distance from `a`'s
    centre to its inliers."""
    depth = np.linalg.norm(points3D[a.inlier_mask] - a.pose.center, axis=1)
    scale = float(np.median(depth)) if len(depth) else 1.0
    return float(np.linalg.norm(a.pose.center - b.pose.center)) / max(scale, 1e-9)


def unsettled(
    r: PoseResult,
    points2D: np.ndarray,
    points3D: np.ndarray,
    opts: PoseOptions,
    scale: float,
) -> str | None:
    """Why the pose `r`, its focal length estimated without a prior, is not well
    determined, or None. The pose is fitted again with the focal length held at
    1 -+ `opts.focal_bracket` times the estimate: if one of those explains the points
    almost as well (truncated cost within `opts.bracket_cost` of the estimate's) and
    stands more than `opts.agree_rel` away, the points do not fix the focal length, nor
    how far the camera stands."""
    max_px = opts.ransac_max_error_px * max(scale, 1.0)
    own = truncated_cost(r, points2D, points3D, max_px)
    inl = r.inlier_mask
    for k in (1.0 - opts.focal_bracket, 1.0 + opts.focal_bracket):
        cam = pycolmap.Camera.create_from_model_name(
            1, r.camera.model.name, 1.0, r.camera.width, r.camera.height
        )
        cam.params = r.camera.params
        cam.focal_length = r.focal_px * k
        other = estimate_pose(points2D[inl], points3D[inl], CameraHypothesis(cam, False, "bracket"),
                              opts, scale)  # fmt: skip
        if other is None:
            continue
        ratio = truncated_cost(other, points2D, points3D, max_px) / max(own, 1e-9)
        share = _apart(r, other, points3D)
        if ratio <= opts.bracket_cost and share > opts.agree_rel:
            return (
                "pose not well determined without a focal length: a focal length "
                f"{abs(k - 1):.0%} off explains the matches as well ({ratio:.2f} of the cost) "
                f"from {share:.0%} of the distance away"
            )
    return None


def truncated_cost(r: PoseResult, points2D: np.ndarray, points3D: np.ndarray, max_px: float):
    """Sum over all correspondences of the squared reprojection error, each capped at
    `max_px` (MSAC's score): comparable between cameras, unlike inlier counts."""
    cam = r.pose.R @ np.asarray(points3D, dtype=float).T + r.pose.t[:, None]
    front = cam[2] > 1e-6
    err = np.full(len(points2D), max_px)
    if front.any():
        uv = np.asarray(r.camera.img_from_cam(np.ascontiguousarray(cam[:, front].T)))
        err[front] = np.minimum(np.linalg.norm(uv - points2D[front], axis=1), max_px)
    return float((err**2).sum())


def best_pose(
    points2D: np.ndarray,
    points3D: np.ndarray,
    hyps: list[CameraHypothesis],
    opts: PoseOptions,
    scale: float,
    width: int,
    height: int,
) -> tuple[PoseResult | None, str | None]:
    """The best hypothesis' pose, or None with the reason none was plausible.

    Without EXIF the estimated focal length is preferred once it rests on enough inliers
    (`MIN_INLIERS_FOCAL`) and explains them clearly better than the map's camera
    (`FOCAL_COST_GAIN`): a free focal length always fits at least as many points, so
    only a count comparison would always pick it, while a phone other than the mapping
    one is exactly the case where the map's focal length is wrong."""
    fixed: PoseResult | None = None
    estimated: PoseResult | None = None
    implausible = False
    for h in hyps:
        r = estimate_pose(points2D, points3D, h, opts, scale)
        if r is None:
            continue
        if h.estimate_focal:
            near_prior = h.prior_focal is None or (
                abs(r.focal_px / h.prior_focal - 1.0) <= EXIF_REFINE_RANGE
            )
            if focal_plausible(r.focal_px, width, height) and near_prior:
                estimated = r
            else:
                implausible = True
        elif fixed is None or r.inliers > fixed.inliers:
            fixed = r
    free = estimated is not None and estimated.focal_source == "estimated"  # no EXIF

    def settled(r: PoseResult) -> tuple[PoseResult | None, str | None]:
        why = unsettled(r, points2D, points3D, opts, scale) if free else None
        return (None, why) if why else (r, None)

    # 5% slack: LO-RANSAC's count varies by a few percent between runs.
    if (
        estimated is not None
        and estimated.inliers >= MIN_INLIERS_FOCAL
        and (fixed is None or estimated.inliers >= 0.95 * fixed.inliers)
    ):
        if fixed is None or not free:
            return settled(estimated)
        max_px = opts.ransac_max_error_px * max(scale, 1.0)
        gain = truncated_cost(estimated, points2D, points3D, max_px) / max(
            truncated_cost(fixed, points2D, points3D, max_px), 1e-9
        )
        if gain <= FOCAL_COST_GAIN:
            return settled(estimated)
    if fixed is not None:
        return fixed, None
    if estimated is not None:
        return settled(estimated)
    return None, "implausible focal length" if implausible else "no pose found"


def sanity_reason(pose: Pose, bounds: dict, opts: PoseOptions) -> str | None:
    """Why a pose cannot be right for this map, or None."""
    c = pose.center
    lo = np.minimum(bounds["points_lo"], bounds["centers_lo"]) - opts.bounds_margin_m
    hi = np.maximum(bounds["points_hi"], bounds["centers_hi"]) + opts.bounds_margin_m
    if not (lo[0] <= c[0] <= hi[0] and lo[2] <= c[2] <= hi[2]):
        return "pose outside the map bounds"
    y_lo = bounds["centers_lo"][1] - opts.height_margin_m
    y_hi = bounds["centers_hi"][1] + opts.height_margin_m
    if not (y_lo <= c[1] <= y_hi):
        return f"implausible camera height ({c[1]:.2f} m)"
    return None


def centre_sigma_m(res: PoseResult, points3D: np.ndarray, sigma_px: float) -> float:
    """How well the inliers determine where the camera stands: the largest standard
    deviation (m) of its centre when each inlier's image position carries `sigma_px` of
    noise, with the rotation free (the centre's block of (J^T J)^-1, J the Jacobian of the
    inliers' projections in the pose's own camera). inf when they do not determine it."""
    m = res.inlier_mask
    X, cam = np.asarray(points3D, float)[m], res.camera
    if cam is None or len(X) < 4:
        return float("inf")
    R0, C0 = res.pose.R, res.pose.center

    def project(p: np.ndarray) -> np.ndarray:
        w = p[:3]
        th = float(np.linalg.norm(w))
        K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        dR = np.eye(3) if th < 1e-12 else (
            np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th**2 * K @ K
        )  # fmt: skip
        Xc = (X - (C0 + p[3:])) @ (dR @ R0).T
        if (Xc[:, 2] <= 1e-6).any():
            return np.full(2 * len(X), np.nan)
        return np.asarray(cam.img_from_cam(Xc), float).reshape(-1)

    base = project(np.zeros(6))
    steps = [1e-5] * 3 + [1e-4] * 3
    J = np.stack([(project(np.eye(6)[k] * h) - base) / h for k, h in enumerate(steps)], axis=1)
    if not np.isfinite(J).all():
        return float("inf")
    try:
        cov = np.linalg.inv(J.T @ J) * sigma_px**2
    except np.linalg.LinAlgError:
        return float("inf")
    ev = np.linalg.eigvalsh(cov[3:, 3:])
    return float(np.sqrt(max(ev.max(), 0.0)))
