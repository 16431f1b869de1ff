"""core.pose.Pose against independent 4x4 homogeneous-matrix computation (numpy.linalg.inv, matrix products)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from touchreg.core.estimate import PoseEstimate
from touchreg.core.pose import Pose
from touchreg.core.simulation import Truth


def _random_pose(rng) -> tuple[Pose, np.ndarray]:
    R = Rotation.random(random_state=rng).as_matrix()
    t = rng.uniform(-200, 200, 3)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return Pose(R, t), T


def _homogeneous(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    h = np.concatenate([pts, np.ones((len(pts), 1))], axis=1)
    out = (T @ h.T).T
    return out[:, :3] / out[:, 3:]


@pytest.mark.parametrize("seed", range(5))
def test_pose_matches_homogeneous_matrices(seed):
    rng = np.random.default_rng(seed)
    (a, Ta), (b, Tb) = _random_pose(rng), _random_pose(rng)
    pts = rng.uniform(-50, 50, (17, 3))
    np.testing.assert_array_equal(a.matrix, Ta)
    np.testing.assert_allclose(a.apply(pts), _homogeneous(Ta, pts), atol=1e-10)
    np.testing.assert_allclose(a.apply(pts[0]), _homogeneous(Ta, pts[:1])[0], atol=1e-10)
    np.testing.assert_allclose(a.inverse().matrix, np.linalg.inv(Ta), atol=1e-12)
    np.testing.assert_allclose(a.apply_inverse(pts), _homogeneous(np.linalg.inv(Ta), pts), atol=1e-10)
    np.testing.assert_allclose((a @ b).matrix, Ta @ Tb, atol=1e-10)
    np.testing.assert_allclose(a.compose(b).apply(pts), a.apply(b.apply(pts)), atol=1e-10)
    np.testing.assert_allclose((a @ a.inverse()).matrix, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(((a @ b) @ a).matrix, (a @ (b @ a)).matrix, atol=1e-9)  # associative
    np.testing.assert_array_equal(Pose.from_matrix(Ta).matrix, Ta)
    np.testing.assert_allclose(a.as_rotation().as_matrix(), Ta[:3, :3], atol=1e-12)


def test_from_scipy_rotation_and_identity():
    r = Rotation.from_euler("ZYX", [30.0, -10.0, 5.0], degrees=True)
    p = Pose.from_rotation(r, [1.0, 2.0, 3.0])
    x = np.array([[1.0, 0.0, 0.0]])
    np.testing.assert_allclose(p.apply(x)[0], r.apply(x[0]) + [1.0, 2.0, 3.0], atol=1e-12)
    np.testing.assert_array_equal(Pose.identity().matrix, np.eye(4))
    np.testing.assert_array_equal(Pose.from_rotation(r).translation, np.zeros(3))


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match="4x4"):
        Pose.from_matrix(np.eye(3))
    with pytest.raises(ValueError, match=r"\(3, 3\) rotation"):
        Pose(np.eye(3), np.zeros(4))
    with pytest.raises(TypeError):
        Pose.identity() @ np.eye(4)


def test_estimate_and_truth_are_object_from_robot_poses():
    rng = np.random.default_rng(7)
    R = Rotation.random(random_state=rng).as_matrix()
    b = rng.uniform(-100, 100, 3)
    M = np.eye(4)  # object-from-robot as a matrix
    M[:3, :3], M[:3, 3] = R, b
    est = PoseEstimate(R, b, np.zeros(3), 1.0)
    np.testing.assert_allclose(est.T_robot_object, np.linalg.inv(M), atol=1e-12)
    pts = rng.uniform(-50, 50, (9, 3))
    np.testing.assert_allclose(est.to_object(pts), _homogeneous(M, pts), atol=1e-10)
    np.testing.assert_allclose(est.to_robot(pts), _homogeneous(np.linalg.inv(M), pts), atol=1e-10)
    truth = Truth(R, b)
    assert truth.R is truth.rotation and truth.b is truth.translation
    np.testing.assert_allclose(truth.to_robot(truth.to_object(pts)), pts, atol=1e-10)
