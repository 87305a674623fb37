"""The world frame and pose conventions every part relies on (DESIGN.md)."""

import numpy as np
import pytest

from pipeline.geometry import (
    Pose,
    heading_deg,
    look_pose,
    matrix_from_quat,
    quat_from_matrix,
    rotation_error_deg,
)


@pytest.mark.parametrize("heading", [-179.0, -90.0, 0.0, 33.0, 90.0, 179.0])
@pytest.mark.parametrize("pitch", [-10.0, 0.0, 12.0])
def test_look_pose_views_along_heading_with_y_down(heading, pitch):
    pose = look_pose((1.0, 1.5, 2.0), heading, pitch)
    assert np.allclose(pose.center, [1.0, 1.5, 2.0])
    assert pose.heading_deg == pytest.approx(heading, abs=1e-9)
    # Camera y points down in the world (+Y up) for an upright camera.
    assert pose.R[1] @ np.array([0, 1.0, 0]) < 0
    assert np.allclose(pose.R @ pose.R.T, np.eye(3))
    assert np.linalg.det(pose.R) == pytest.approx(1.0)
    # A point straight ahead projects to the optical axis.
    ahead = pose.center + 3.0 * pose.viewing_direction
    assert np.allclose((pose.R @ ahead + pose.t)[:2], 0, atol=1e-9)


def test_camera_x_points_right_of_the_viewing_direction():
    # Looking along +x with +Y up in a right-handed frame, the right hand points to +z
    # (so a plan drawn with x to the right has z pointing down, as a top view).
    pose = look_pose((0, 1.5, 0), 0.0)
    assert np.allclose(pose.R[0], [0, 0, 1])


def test_quaternion_round_trip_and_json():
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = matrix_from_quat(q)
        q2 = quat_from_matrix(R)
        assert q2[0] >= 0
        assert np.allclose(matrix_from_quat(q2), R)
    pose = look_pose((2, 1.4, 3), 120, 5, 2)
    back = Pose.from_json(pose.to_json())
    assert rotation_error_deg(back.R, pose.R) < 1e-6
    assert np.allclose(back.t, pose.t)


def test_heading_range():
    assert heading_deg([1, 0, 0]) == 0.0
    assert heading_deg([0, 0, 1]) == 90.0
    assert heading_deg([-1, 0, 0]) == -180.0  # [-180, 180)
