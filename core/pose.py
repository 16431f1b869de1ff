"""One rigid transform type, SE(3): ``x' = R x + t`` (a rotation matrix and a translation).

Conventions used with it (docs/design.md, "Frames"): the filter estimates object-from-robot,
``x_O = R x_R + b``; what a user wants is the object in robot coordinates, its inverse,
``T_robot_object = [[R^T, -R^T b], [0, 1]]``. Points are rows: ``apply`` maps an (N, 3) array (or one
point) and ``apply_inverse`` maps back without forming the inverse, ``(x' - t) R``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation


@dataclass(frozen=True)
class Pose:
    """``x' = rotation @ x + translation``; compose with ``a @ b`` (apply ``b`` first, then ``a``)."""

    rotation: np.ndarray  # (3, 3), orthonormal, det +1
    translation: np.ndarray  # (3,)

    def __post_init__(self) -> None:
        R = np.asarray(self.rotation, float)
        t = np.asarray(self.translation, float)
        if R.shape != (3, 3) or t.shape != (3,):
            raise ValueError(f"a pose is a (3, 3) rotation and a (3,) translation, got {R.shape} and {t.shape}")
        object.__setattr__(self, "rotation", R)
        object.__setattr__(self, "translation", t)

    # -- construction --------------------------------------------------------------------------------------
    @classmethod
    def identity(cls) -> Pose:
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_matrix(cls, T: np.ndarray) -> Pose:
        """From a 4x4 homogeneous matrix ``[[R, t], [0, 1]]``."""
        T = np.asarray(T, float)
        if T.shape != (4, 4):
            raise ValueError(f"a homogeneous transform is 4x4, got {T.shape}")
        return cls(T[:3, :3].copy(), T[:3, 3].copy())

    @classmethod
    def from_rotation(cls, rotation: Rotation, translation=(0.0, 0.0, 0.0)) -> Pose:
        """From a :class:`scipy.spatial.transform.Rotation` (a single one) and a translation."""
        return cls(rotation.as_matrix(), np.asarray(translation, float))

    # -- algebra -------------------------------------------------------------------------------------------
    @property
    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous matrix."""
        T = np.eye(4)
        T[:3, :3] = self.rotation
        T[:3, 3] = self.translation
        return T

    def inverse(self) -> Pose:
        """``x = R^T x' - R^T t``."""
        return Pose(self.rotation.T, -self.rotation.T @ self.translation)

    def compose(self, other: Pose) -> Pose:
        """``self ∘ other``: apply ``other``, then ``self``."""
        return Pose(self.rotation @ other.rotation, self.rotation @ other.translation + self.translation)

    def __matmul__(self, other: Pose) -> Pose:
        if not isinstance(other, Pose):  # an array would be taken for points: say so instead
            raise TypeError(f"Pose @ {type(other).__name__}: compose poses with @, map points with apply()")
        return self.compose(other)

    def apply(self, points) -> np.ndarray:
        """``R x + t`` for points as rows, (N, 3) or (3,)."""
        return np.asarray(points) @ self.rotation.T + self.translation

    def apply_inverse(self, points) -> np.ndarray:
        """``R^T (x' - t)`` for points as rows: the inverse map, without forming the inverse."""
        return (np.asarray(points) - self.translation) @ self.rotation

    def as_rotation(self) -> Rotation:
        return Rotation.from_matrix(self.rotation)
