"""Rigid transforms: quaternions (w, x, y, z, as nuScenes stores them) and 4x4 homogeneous matrices."""

from __future__ import annotations

import numpy as np


def unit_quaternion(q, field: str = "quaternion") -> np.ndarray:
    """(4,) quaternion w, x, y, z of any finite, non-zero norm -> the unit quaternion, float64; ValueError naming
    `field` otherwise. Every quaternion read from input data is normalised here.

    It is scaled by its largest absolute component before the norm is taken: the squared norm of
    [1e200, 1e200, 0, 0] overflows to inf, q / inf is the zero quaternion, and its matrix is the identity.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (4,):
        raise ValueError(f"{field}: expected a quaternion of 4 numbers w, x, y, z, got shape {q.shape}")
    if not np.isfinite(q).all():
        raise ValueError(f"{field}: expected finite numbers, got {q.tolist()}")
    largest = np.abs(q).max()
    if largest == 0:
        raise ValueError(f"{field}: the zero quaternion is no rotation")
    q = q / largest
    return q / np.linalg.norm(q)


def quat_to_matrix(q, field: str = "quaternion") -> np.ndarray:
    """(4,) quaternion w, x, y, z (any finite, non-zero norm) -> (3, 3) rotation matrix, float64."""
    w, x, y, z = unit_quaternion(q, field)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(R) -> np.ndarray:
    """(3, 3) rotation matrix -> (4,) unit quaternion w, x, y, z with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    t = np.trace(R)
    if t > 0:
        s = 2.0 * np.sqrt(1.0 + t)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q = [0.0] * 4
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q = np.asarray(q)
    return q if q[0] >= 0 else -q


def transform(rotation, translation) -> np.ndarray:
    """4x4 matrix mapping child-frame points into the parent frame: p_parent = R p_child + t.

    `rotation` is a (4,) quaternion w, x, y, z or a (3, 3) matrix; `translation` is (3,) metres.
    """
    rotation = np.asarray(rotation, dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(rotation) if rotation.shape == (4,) else rotation
    T[:3, 3] = np.asarray(translation, dtype=np.float64)
    return T


def invert(T) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (exact: transpose of the rotation)."""
    T = np.asarray(T, dtype=np.float64)
    inv = np.eye(4)
    inv[:3, :3] = T[:3, :3].T
    inv[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return inv


def apply(T, points) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points; returns (N, 3) float64."""
    points = np.asarray(points, dtype=np.float64)
    return points @ T[:3, :3].T + T[:3, 3]


def yaw_of(R) -> float:
    """Heading (rotation about z, radians) of a 3x3 rotation: the angle of its x axis in the xy plane."""
    return float(np.arctan2(R[1, 0], R[0, 0]))
