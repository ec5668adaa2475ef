r"""Rigid transforms in 3-D: SE(3) as 4×4 homogeneous matrices.

Naming (docs/conventions.md): ``T_dst_src`` maps points expressed in frame ``src`` to frame
``dst``, so ``T_body_cam = compose(T_body_head, T_head_cam)`` (equivalently
``T_body_head @ T_head_cam``) and ``p_body = apply_points(T_body_cam, p_cam)``.

Rotations are exchanged as rotation vectors (axis × angle, rad) or unit quaternions in
scalar-last order ``(x, y, z, w)`` (the order of ROS and SciPy). Every function broadcasts over
leading dimensions: a stack of transforms ``(..., 4, 4)`` with a stack of points ``(..., 3)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ulscal.errors import ShapeError
from ulscal.geometry._checks import as_matrices, as_vectors

__all__ = [
    "make_transform",
    "compose",
    "invert",
    "apply_points",
    "apply_directions",
    "R_from_rotvec",
    "rotvec_from_R",
    "R_from_quat",
    "quat_from_R",
    "transform_from_rotvec",
    "rotvec_t_from_transform",
    "transform_from_quat",
    "quat_t_from_transform",
    "rotation_angle",
    "Transform",
]


def make_transform(R, t) -> np.ndarray:
    """Assemble homogeneous transforms from rotations and translations.

    Parameters
    ----------
    R : array_like, shape (..., 3, 3)
        Rotation matrices (``R_dst_src``).
    t : array_like, shape (..., 3)
        Translations: the origin of ``src`` expressed in ``dst`` (m).

    Returns
    -------
    T : ndarray, shape (..., 4, 4)
    """
    R = as_matrices(R, 3, 3, "R")
    t = as_vectors(t, 3, "t")
    lead = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(lead + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def _check_T(T, name="T") -> np.ndarray:
    return as_matrices(T, 4, 4, name)


def compose(T_ab, T_bc) -> np.ndarray:
    """``T_ac = T_ab ∘ T_bc``; shapes (..., 4, 4) broadcast."""
    return np.matmul(_check_T(T_ab, "T_ab"), _check_T(T_bc, "T_bc"))


def invert(T_ab) -> np.ndarray:
    """Inverse of rigid transforms, exactly: ``T_ba = [Rᵀ, -Rᵀ t]``; shape (..., 4, 4)."""
    T_ab = _check_T(T_ab, "T_ab")
    R = T_ab[..., :3, :3]
    t = T_ab[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_transform(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def apply_points(T_dst_src, p_src) -> np.ndarray:
    """Map points: ``p_dst = R p_src + t``.

    Parameters
    ----------
    T_dst_src : array_like, shape (..., 4, 4)
    p_src : array_like, shape (..., 3)
        Points in frame ``src`` (m).

    Returns
    -------
    p_dst : ndarray, shape (..., 3), points in frame ``dst`` (m).
    """
    T = _check_T(T_dst_src, "T_dst_src")
    p = as_vectors(p_src, 3, "p_src")
    return np.einsum("...ij,...j->...i", T[..., :3, :3], p) + T[..., :3, 3]


def apply_directions(T_dst_src, v_src) -> np.ndarray:
    """Map directions (free vectors): ``v_dst = R v_src``; the translation does not apply."""
    T = _check_T(T_dst_src, "T_dst_src")
    v = as_vectors(v_src, 3, "v_src")
    return np.einsum("...ij,...j->...i", T[..., :3, :3], v)


def _skew(w: np.ndarray) -> np.ndarray:
    S = np.zeros(w.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -w[..., 2], w[..., 1]
    S[..., 1, 0], S[..., 1, 2] = w[..., 2], -w[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -w[..., 1], w[..., 0]
    return S


def R_from_rotvec(rvec) -> np.ndarray:
    r"""Rotation matrices from rotation vectors (Rodrigues).

    ``R = I + sin θ/θ [r]ₓ + (1 - cos θ)/θ² [r]ₓ²`` with θ = ‖r‖, using Taylor series of
    the two coefficients for θ < 1e-4 so that tiny angles stay exact.

    Parameters
    ----------
    rvec : array_like, shape (..., 3), rad.

    Returns
    -------
    R : ndarray, shape (..., 3, 3)
    """
    r = as_vectors(rvec, 3, "rvec")
    th2 = np.sum(r * r, axis=-1)
    th = np.sqrt(th2)
    small = th < 1e-4
    safe = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0 + th2 * th2 / 120.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - th2 / 24.0 + th2 * th2 / 720.0, (1.0 - np.cos(safe)) / (safe * safe))
    K = _skew(r)
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def quat_from_R(R) -> np.ndarray:
    """Unit quaternions ``(x, y, z, w)`` with w ≥ 0 from rotation matrices (Shepperd's method).

    Parameters
    ----------
    R : array_like, shape (..., 3, 3)

    Returns
    -------
    q : ndarray, shape (..., 4), scalar last.
    """
    R = as_matrices(R, 3, 3, "R")
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    # Four candidate formulas; use the one with the largest pivot for stability.
    cand = np.stack([tr, m00, m11, m22], axis=-1)
    k = np.argmax(cand, axis=-1)
    q = np.empty(R.shape[:-2] + (4,))
    r21, r12 = R[..., 2, 1], R[..., 1, 2]
    r02, r20 = R[..., 0, 2], R[..., 2, 0]
    r10, r01 = R[..., 1, 0], R[..., 0, 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        s0 = 2.0 * np.sqrt(np.maximum(1.0 + tr, 1e-300))
        q0 = np.stack([(r21 - r12) / s0, (r02 - r20) / s0, (r10 - r01) / s0, 0.25 * s0], -1)
        s1 = 2.0 * np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 1e-300))
        q1 = np.stack([0.25 * s1, (r01 + r10) / s1, (r02 + r20) / s1, (r21 - r12) / s1], -1)
        s2 = 2.0 * np.sqrt(np.maximum(1.0 + m11 - m00 - m22, 1e-300))
        q2 = np.stack([(r01 + r10) / s2, 0.25 * s2, (r12 + r21) / s2, (r02 - r20) / s2], -1)
        s3 = 2.0 * np.sqrt(np.maximum(1.0 + m22 - m00 - m11, 1e-300))
        q3 = np.stack([(r02 + r20) / s3, (r12 + r21) / s3, 0.25 * s3, (r10 - r01) / s3], -1)
    q = np.choose(k[..., None], [q0, q1, q2, q3])
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def R_from_quat(q) -> np.ndarray:
    """Rotation matrices from quaternions ``(x, y, z, w)`` (normalised on entry).

    Parameters
    ----------
    q : array_like, shape (..., 4)

    Returns
    -------
    R : ndarray, shape (..., 3, 3)
    """
    q = as_vectors(q, 4, "q")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise ShapeError("quaternion of zero norm cannot be normalised")
    x, y, z, w = np.moveaxis(q / n, -1, 0)
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def rotvec_from_R(R) -> np.ndarray:
    """Rotation vectors (rad) from rotation matrices; angle in [0, π], robust at 0 and π.

    Goes through the quaternion: θ = 2 atan2(‖v‖, w), axis = v/‖v‖.
    """
    q = quat_from_R(R)
    v, w = q[..., :3], q[..., 3]
    nv = np.linalg.norm(v, axis=-1)
    th = 2.0 * np.arctan2(nv, w)
    small = nv < 1e-12
    # For tiny angles θ/‖v‖ → 2/w.
    scale = np.where(small, 2.0 / np.where(w == 0, 1.0, w), th / np.where(small, 1.0, nv))
    return v * scale[..., None]


def rotation_angle(R) -> np.ndarray:
    """Rotation angle (rad, in [0, π]) of rotation matrices, shape (...)."""
    return np.linalg.norm(rotvec_from_R(R), axis=-1)


def transform_from_rotvec(rvec, t) -> np.ndarray:
    """``T`` (..., 4, 4) from a rotation vector (..., 3) in rad and translation (..., 3) in m."""
    return make_transform(R_from_rotvec(rvec), t)


def rotvec_t_from_transform(T):
    """Inverse of `transform_from_rotvec`: returns ``(rvec, t)``, shapes (..., 3) each."""
    T = _check_T(T)
    return rotvec_from_R(T[..., :3, :3]), T[..., :3, 3].copy()


def transform_from_quat(q, t) -> np.ndarray:
    """``T`` (..., 4, 4) from a quaternion (..., 4), scalar last, and translation (..., 3) in m."""
    return make_transform(R_from_quat(q), t)


def quat_t_from_transform(T):
    """Inverse of `transform_from_quat`: returns ``(q, t)`` with q scalar last and w ≥ 0."""
    T = _check_T(T)
    return quat_from_R(T[..., :3, :3]), T[..., :3, 3].copy()


@dataclass(frozen=True)
class Transform:
    """A rigid transform that knows its frames: maps points from ``src`` to ``dst``.

    ``Transform(M, "body", "head") @ Transform(N, "head", "cam")`` gives the ``body←cam``
    transform; composing transforms whose inner frames differ raises `ValueError`, so a
    frame mix-up fails loudly instead of producing a wrong cloud.

    Attributes
    ----------
    matrix : ndarray, shape (4, 4)
    dst, src : str
        Frame names (docs/conventions.md).
    """

    matrix: np.ndarray
    dst: str
    src: str

    def __post_init__(self):
        M = _check_T(self.matrix, "matrix")
        if M.shape != (4, 4):
            raise ShapeError(f"Transform holds one 4×4 matrix; got {M.shape}")
        R = M[:3, :3]
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0:
            raise ValueError("Transform matrix is not a proper rigid transform (R not orthonormal)")
        object.__setattr__(self, "matrix", M.copy())

    def __matmul__(self, other: "Transform") -> "Transform":
        if not isinstance(other, Transform):
            return NotImplemented
        if self.src != other.dst:
            raise ValueError(
                f"cannot compose T_{self.dst}_{self.src} with T_{other.dst}_{other.src}: "
                f"inner frames '{self.src}' and '{other.dst}' differ"
            )
        return Transform(self.matrix @ other.matrix, self.dst, other.src)

    def inv(self) -> "Transform":
        """The inverse transform, ``dst`` and ``src`` swapped."""
        return Transform(invert(self.matrix), self.src, self.dst)

    def apply(self, p_src) -> np.ndarray:
        """Map points (..., 3) from ``src`` to ``dst``."""
        return apply_points(self.matrix, p_src)

    def apply_directions(self, v_src) -> np.ndarray:
        """Map directions (..., 3) from ``src`` to ``dst``."""
        return apply_directions(self.matrix, v_src)

    @property
    def name(self) -> str:
        return f"T_{self.dst}_{self.src}"
