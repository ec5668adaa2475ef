r"""Planar poses (SE(2)) with the compounding operators of Smith, Self and Cheeseman.

A pose is an array ``(..., 3)`` holding ``(x_m, y_m, theta_rad)``: the pose of frame B in frame
A, ``x_AB``. The compounding ``x_AC = x_AB ⊕ x_BC`` and inversion ``x_BA = ⊖ x_AB`` are

.. math::
    x_{AB} \oplus x_{BC} = \begin{pmatrix} x_1 + x_2 \cos θ_1 - y_2 \sin θ_1 \\
                                           y_1 + x_2 \sin θ_1 + y_2 \cos θ_1 \\
                                           θ_1 + θ_2 \end{pmatrix}, \qquad
    \ominus x_{AB} = \begin{pmatrix} -x_1 \cos θ_1 - y_1 \sin θ_1 \\
                                     x_1 \sin θ_1 - y_1 \cos θ_1 \\ -θ_1 \end{pmatrix}

with angles wrapped to (-π, π]. The Jacobians are those used to propagate covariances in the
MSIS papers (``P_AC ≈ J1 P_AB J1ᵀ + J2 P_BC J2ᵀ``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ulscal.geometry._checks import as_vectors

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

__all__ = [
    "wrap_angle",
    "oplus",
    "ominus",
    "oplus_point",
    "oplus_jacobians",
    "ominus_jacobian",
    "oplus_point_jacobians",
    "matrix_from_pose2",
    "pose2_from_matrix",
]


def wrap_angle(theta_rad) -> np.ndarray:
    """Wrap angles (rad) to the interval (-π, π]."""
    a = np.asarray(theta_rad, dtype=np.float64)
    w = np.mod(a + np.pi, 2.0 * np.pi) - np.pi
    return np.where(w == -np.pi, np.pi, w)


def oplus(x_ab, x_bc) -> np.ndarray:
    """Compound two poses: ``x_ac = x_ab ⊕ x_bc``; shapes (..., 3) broadcast."""
    a = as_vectors(x_ab, 3, "x_ab")
    b = as_vectors(x_bc, 3, "x_bc")
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack(
        [
            a[..., 0] + b[..., 0] * c - b[..., 1] * s,
            a[..., 1] + b[..., 0] * s + b[..., 1] * c,
            wrap_angle(a[..., 2] + b[..., 2]),
        ],
        axis=-1,
    )


def ominus(x_ab) -> np.ndarray:
    """Invert poses: ``x_ba = ⊖ x_ab``, so that ``x_ab ⊕ (⊖ x_ab) = 0``; shape (..., 3)."""
    a = as_vectors(x_ab, 3, "x_ab")
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack(
        [
            -a[..., 0] * c - a[..., 1] * s,
            a[..., 0] * s - a[..., 1] * c,
            wrap_angle(-a[..., 2]),
        ],
        axis=-1,
    )


def oplus_point(x_ab, p_b) -> np.ndarray:
    """Express points of frame B in frame A: ``p_a = x_ab ⊕ p_b``; p shapes (..., 2), m."""
    a = as_vectors(x_ab, 3, "x_ab")
    p = as_vectors(p_b, 2, "p_b")
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack(
        [a[..., 0] + p[..., 0] * c - p[..., 1] * s, a[..., 1] + p[..., 0] * s + p[..., 1] * c],
        axis=-1,
    )


def oplus_jacobians(x_ab: ArrayLike, x_bc: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of ``x_ab ⊕ x_bc`` w.r.t. ``x_ab`` (J1) and ``x_bc`` (J2), each (..., 3, 3)."""
    a = as_vectors(x_ab, 3, "x_ab")
    b = as_vectors(x_bc, 3, "x_bc")
    lead = np.broadcast_shapes(a.shape[:-1], b.shape[:-1])
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    J1 = np.broadcast_to(np.eye(3), lead + (3, 3)).copy()
    J1[..., 0, 2] = -b[..., 0] * s - b[..., 1] * c
    J1[..., 1, 2] = b[..., 0] * c - b[..., 1] * s
    J2 = np.zeros(lead + (3, 3))
    J2[..., 0, 0], J2[..., 0, 1] = c, -s
    J2[..., 1, 0], J2[..., 1, 1] = s, c
    J2[..., 2, 2] = 1.0
    return J1, J2


def ominus_jacobian(x_ab) -> np.ndarray:
    """Jacobian of ``⊖ x_ab`` w.r.t. ``x_ab``, shape (..., 3, 3)."""
    a = as_vectors(x_ab, 3, "x_ab")
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x, y = a[..., 0], a[..., 1]
    J = np.zeros(a.shape[:-1] + (3, 3))
    J[..., 0, 0], J[..., 0, 1], J[..., 0, 2] = -c, -s, x * s - y * c
    J[..., 1, 0], J[..., 1, 1], J[..., 1, 2] = s, -c, x * c + y * s
    J[..., 2, 2] = -1.0
    return J


def oplus_point_jacobians(x_ab: ArrayLike, p_b: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of ``x_ab ⊕ p_b`` w.r.t. the pose (..., 2, 3) and the point (..., 2, 2)."""
    a = as_vectors(x_ab, 3, "x_ab")
    p = as_vectors(p_b, 2, "p_b")
    lead = np.broadcast_shapes(a.shape[:-1], p.shape[:-1])
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    Jx = np.zeros(lead + (2, 3))
    Jx[..., 0, 0] = 1.0
    Jx[..., 1, 1] = 1.0
    Jx[..., 0, 2] = -p[..., 0] * s - p[..., 1] * c
    Jx[..., 1, 2] = p[..., 0] * c - p[..., 1] * s
    Jp = np.zeros(lead + (2, 2))
    Jp[..., 0, 0], Jp[..., 0, 1] = c, -s
    Jp[..., 1, 0], Jp[..., 1, 1] = s, c
    return Jx, Jp


def matrix_from_pose2(x_ab) -> np.ndarray:
    """Homogeneous 3×3 matrices (..., 3, 3) of poses (..., 3)."""
    a = as_vectors(x_ab, 3, "x_ab")
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    M = np.zeros(a.shape[:-1] + (3, 3))
    M[..., 0, 0], M[..., 0, 1], M[..., 0, 2] = c, -s, a[..., 0]
    M[..., 1, 0], M[..., 1, 1], M[..., 1, 2] = s, c, a[..., 1]
    M[..., 2, 2] = 1.0
    return M


def pose2_from_matrix(M) -> np.ndarray:
    """Poses (..., 3) from homogeneous 3×3 matrices (..., 3, 3)."""
    from ulscal.geometry._checks import as_matrices

    M = as_matrices(M, 3, 3, "M")
    return np.stack([M[..., 0, 2], M[..., 1, 2], np.arctan2(M[..., 1, 0], M[..., 0, 0])], axis=-1)
