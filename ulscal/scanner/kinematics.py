"""Stepper head kinematics: steps → head angle (zero offset, backlash) → ``T_body_head``.

Model (DESIGN §5): the head turns about an axis (unit direction ``a``, through point ``c``,
body frame) by

.. math:: θ = s · Δ + θ_0 - d · β / 2

where ``s`` is the step index, ``Δ`` the step angle (``step_deg``), ``θ_0`` the zero offset,
``β`` the gear backlash and ``d ∈ {+1, -1}`` the direction of the last motion before the
frame was taken (approaching a step from below leaves the output lagging by half the play,
from above leading by it). The head pose is then

.. math:: T_{body,head}(θ) = \\begin{bmatrix} R_a(θ) & c - R_a(θ) c \\\\ 0 & 1 \\end{bmatrix} T_{body,head_0}

with ``R_a(θ)`` the rotation by θ about ``a`` and ``T_body_head0`` the head pose at θ = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ulscal.errors import UlscalError
from ulscal.geometry.transforms import R_from_rotvec, make_transform

__all__ = ["HeadKinematics", "SectorError", "scan_steps"]


class SectorError(UlscalError, ValueError):
    """A requested head position lies outside the mechanical sector."""


@dataclass(frozen=True)
class HeadKinematics:
    """Steps → angle → head pose; see the module docstring.

    Attributes
    ----------
    step_deg : float
        Output angle of one step, degrees.
    zero_offset_deg : float
        Head angle at step 0 (mean of both approach directions), degrees.
    backlash_deg : float
        Difference between the angles reached from the two directions, degrees.
    axis_body : ndarray, shape (3,)
        Unit rotation axis, body frame.
    axis_point_body_m : ndarray, shape (3,)
        A point on the axis, body frame, m.
    T_body_head0 : ndarray, shape (4, 4)
        Head pose at angle 0.
    sector_deg : (float, float)
        Mechanical limits of the head angle, degrees.
    """

    step_deg: float
    zero_offset_deg: float
    backlash_deg: float
    axis_body: np.ndarray
    axis_point_body_m: np.ndarray
    T_body_head0: np.ndarray
    sector_deg: tuple = (-85.0, 85.0)

    @classmethod
    def from_head_spec(cls, head) -> "HeadKinematics":
        """From a device profile's `HeadSpec` (the true values of a virtual device)."""
        return cls(head.step_deg, head.zero_offset_deg, head.backlash_deg, np.asarray(head.axis_body),
                   np.asarray(head.axis_point_body_m), np.asarray(head.T_body_head0), tuple(head.sector_deg))

    def angle_deg(self, step, direction) -> np.ndarray:
        """Head angle (degrees) at step index(es) ``step`` reached moving in ``direction`` (±1)."""
        d = np.asarray(direction)
        if not np.all(np.isin(d, (-1, 1))):
            raise ValueError(f"direction must be +1 or -1; got {direction}")
        return np.asarray(step) * self.step_deg + self.zero_offset_deg - d * (0.5 * self.backlash_deg)

    def step_for_angle(self, angle_deg: float) -> int:
        """Nearest step index to a nominal head angle (ignoring backlash)."""
        return int(round((angle_deg - self.zero_offset_deg) / self.step_deg))

    def check_in_sector(self, angle_deg) -> None:
        lo, hi = self.sector_deg
        a = np.asarray(angle_deg)
        if np.any(a < lo - 1e-9) or np.any(a > hi + 1e-9):
            raise SectorError(f"head angle {np.min(a):.3f}..{np.max(a):.3f}° outside the sector [{lo}, {hi}]°")

    def T_body_head(self, angle_deg) -> np.ndarray:
        """Head poses (..., 4, 4) at head angle(s) in degrees."""
        th = np.radians(np.asarray(angle_deg, dtype=np.float64))
        a = self.axis_body / np.linalg.norm(self.axis_body)
        R = R_from_rotvec(th[..., None] * a)
        c = self.axis_point_body_m
        T_rot = make_transform(R, c - np.einsum("...ij,j->...i", R, c))
        return T_rot @ self.T_body_head0

    def T_body_head_at_step(self, step, direction) -> np.ndarray:
        """Head poses at step index(es) reached moving in ``direction``."""
        return self.T_body_head(self.angle_deg(step, direction))


def scan_steps(start_step: int, stop_step: int, increment: int = 1, *, bidirectional: bool = False):
    """Step indices and directions of a sector scan.

    Parameters
    ----------
    start_step, stop_step : int
        First and last step index (inclusive); the scan runs from start to stop.
    increment : int
        Steps between frames (> 0).
    bidirectional : bool
        Also scan back from stop to start (a ping-pong sweep).

    Returns
    -------
    steps : ndarray of int, shape (F,)
    directions : ndarray of int, shape (F,)
        +1 or -1: the direction in which each step was approached. The first frame of a sweep
        is approached in the sweep's direction (the head backs up before it starts).
    """
    if increment <= 0:
        raise ValueError(f"increment must be > 0; got {increment}")
    d = 1 if stop_step >= start_step else -1
    fwd = np.arange(start_step, stop_step + d, d * increment)
    steps = [fwd]
    dirs = [np.full(fwd.size, d)]
    if bidirectional:
        back = fwd[::-1]
        steps.append(back)
        dirs.append(np.full(back.size, -d))
    return np.concatenate(steps).astype(np.int64), np.concatenate(dirs).astype(np.int64)
