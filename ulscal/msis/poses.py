"""Poses: time-stamped planar vehicle poses with covariance, and their interpolation per beam.

A `Poses` holds ``x_world_vehicle`` (SE(2): ``(x_m, y_m, theta_rad)``, docs/conventions.md) at
increasing times, optionally with a 3×3 covariance each. It is what dead reckoning (or a
navigation log) gives the acoustic-image builder: each beam's pose is interpolated at its ping
time — linearly in x and y, along the shorter arc in θ — and the sonar's mounting on the vehicle
``x_vehicle_sonar`` is compounded with ⊕.

File format (CSV, one header line, ``#`` comments)::

    time_s,x_m,y_m,theta_rad[,var_x,var_y,var_theta]

extra columns are ignored; the time base must be the recording's (a ROS bag's header stamps).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ulscal.geometry.se2 import oplus, oplus_jacobians, wrap_angle
from ulscal.msis.beams import MsisError

if TYPE_CHECKING:
    from _typeshed import StrPath
    from numpy.typing import ArrayLike

__all__ = ["PoseError", "PoseCoverageError", "Poses", "read_poses_csv", "write_poses_csv"]


class PoseError(MsisError):
    """A pose series that is malformed (columns, order, non-finite values)."""


class PoseCoverageError(PoseError):
    """A pose series that does not cover the times it is asked for."""


@dataclass(frozen=True, eq=False)
class Poses:
    """Time-stamped SE(2) poses of the vehicle in the world.

    Attributes
    ----------
    time_s : (M,) float64
        Strictly increasing times, s.
    x_world_vehicle : (M, 3) float64
        ``(x_m, y_m, theta_rad)``.
    cov : (M, 3, 3) float64 or None
        Covariance of each pose (m², rad²), if known.
    """

    time_s: np.ndarray
    x_world_vehicle: np.ndarray
    cov: np.ndarray | None = None

    def __post_init__(self) -> None:
        t = np.asarray(self.time_s, dtype=np.float64)
        x = np.asarray(self.x_world_vehicle, dtype=np.float64)
        if t.ndim != 1 or x.shape != (t.size, 3):
            raise PoseError(f"poses need time_s (M,) and x_world_vehicle (M, 3); got {t.shape} and {x.shape}")
        if t.size == 0:
            raise PoseError("an empty pose series")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(x))):
            raise PoseError("pose series with non-finite values")
        if t.size > 1 and np.any(np.diff(t) <= 0):
            k = int(np.argmax(np.diff(t) <= 0))
            raise PoseError(f"pose times must increase strictly; row {k + 1} ({t[k + 1]:.6f} s) does not")
        object.__setattr__(self, "time_s", t)
        x = x.copy()
        x[:, 2] = wrap_angle(x[:, 2])
        object.__setattr__(self, "x_world_vehicle", x)
        if self.cov is not None:
            c = np.asarray(self.cov, dtype=np.float64)
            if c.shape != (t.size, 3, 3):
                raise PoseError(f"cov must be (M, 3, 3), got {c.shape}")
            bad = ~np.isfinite(c).all(axis=(1, 2)) | (np.diagonal(c, axis1=1, axis2=2) < 0).any(axis=1)
            if bad.any():
                k = int(np.flatnonzero(bad)[0])
                raise PoseError(f"the covariance of pose {k} (t = {t[k]:.3f} s) is not finite or has a negative "
                                f"variance ({int(bad.sum())} such poses): give finite variances ≥ 0, or none at all "
                                "(leave the var_* columns out)")
            object.__setattr__(self, "cov", c)

    def __len__(self) -> int:
        return int(self.time_s.size)

    @classmethod
    def static(cls, t0_s: float, t1_s: float, x_world_vehicle: ArrayLike = (0.0, 0.0, 0.0)) -> "Poses":
        """A vehicle that does not move over ``[t0_s, t1_s]``."""
        x = np.asarray(x_world_vehicle, dtype=np.float64)
        return cls(np.array([t0_s, max(t1_s, t0_s + 1e-6)]), np.stack([x, x]))

    def covers(self, t_s: ArrayLike) -> bool:
        t = np.asarray(t_s, dtype=np.float64)
        return bool(t.size == 0 or (t.min() >= self.time_s[0] - 1e-9 and t.max() <= self.time_s[-1] + 1e-9))

    def at(self, t_s: ArrayLike) -> np.ndarray:
        """Poses ``x_world_vehicle`` (..., 3) interpolated at times ``t_s`` (...).

        Raises
        ------
        PoseCoverageError
            If some time lies outside the series (no extrapolation).
        """
        t = np.asarray(t_s, dtype=np.float64)
        if not self.covers(t):
            raise PoseCoverageError(
                f"the poses cover {self.time_s[0]:.3f}–{self.time_s[-1]:.3f} s but are needed for "
                f"{t.min():.3f}–{t.max():.3f} s: give poses over the whole recording (same clock), "
                "or none for a static vehicle")
        if len(self) == 1:
            return np.broadcast_to(self.x_world_vehicle[0], t.shape + (3,)).copy()
        tc = np.clip(t, self.time_s[0], self.time_s[-1])
        k = np.clip(np.searchsorted(self.time_s, tc, side="right") - 1, 0, len(self) - 2)
        w = (tc - self.time_s[k]) / (self.time_s[k + 1] - self.time_s[k])
        a, b = self.x_world_vehicle[k], self.x_world_vehicle[k + 1]
        out: np.ndarray = a + w[..., None] * (b - a)
        out[..., 2] = wrap_angle(a[..., 2] + w * wrap_angle(b[..., 2] - a[..., 2]))
        return out

    def sonar_at(self, t_s: ArrayLike, x_vehicle_sonar: ArrayLike = (0.0, 0.0, 0.0)) -> np.ndarray:
        """Sonar poses ``x_world_sonar = x_world_vehicle(t) ⊕ x_vehicle_sonar``, (..., 3)."""
        return oplus(self.at(t_s), np.asarray(x_vehicle_sonar, dtype=np.float64))

    def cov_at(self, t_s: ArrayLike) -> np.ndarray | None:
        """Covariances of ``x_world_vehicle`` (..., 3, 3) at times ``t_s``, linearly interpolated
        between the samples (exact for a random walk's linearly growing variance); None when the
        series has none.

        Raises
        ------
        PoseCoverageError
            If some time lies outside the series.
        """
        if self.cov is None:
            return None
        t = np.asarray(t_s, dtype=np.float64)
        self.at(t)                                            # the same coverage check
        if len(self) == 1:
            return np.broadcast_to(self.cov[0], t.shape + (3, 3)).copy()
        tc = np.clip(t, self.time_s[0], self.time_s[-1])
        k = np.clip(np.searchsorted(self.time_s, tc, side="right") - 1, 0, len(self) - 2)
        w = ((tc - self.time_s[k]) / (self.time_s[k + 1] - self.time_s[k]))[..., None, None]
        cov: np.ndarray = (1.0 - w) * self.cov[k] + w * self.cov[k + 1]
        return cov

    def sonar_cov_at(self, t_s: ArrayLike, x_vehicle_sonar: ArrayLike = (0.0, 0.0, 0.0)) -> np.ndarray | None:
        """Covariances (..., 3, 3) of the sonar poses `sonar_at` gives: the vehicle's through
        ``∂(x ⊕ x_vehicle_sonar)/∂x`` (the mounting taken as exact); None without covariances."""
        c = self.cov_at(t_s)
        if c is None:
            return None
        J1, _ = oplus_jacobians(self.at(t_s), np.asarray(x_vehicle_sonar, dtype=np.float64))
        out: np.ndarray = J1 @ c @ np.swapaxes(J1, -1, -2)
        return out


def read_poses_csv(path: StrPath) -> Poses:
    """Read a pose file (module doc). Raises `PoseError` naming the file and the line."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise PoseError(f"{path}: cannot read the pose file ({e})") from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise PoseError(f"{path}: no poses")
    try:
        rows = list(csv.reader(lines))
    except csv.Error as e:                      # e.g. a field larger than the csv module's limit
        raise PoseError(f"{path}: not a pose file (CSV: {e})") from None
    head = [h.strip() for h in rows[0]]
    need = ["time_s", "x_m", "y_m", "theta_rad"]
    missing = [h for h in need if h not in head]
    if missing:
        raise PoseError(f"{path}: the header line must name {','.join(need)} (missing: {', '.join(missing)}); "
                        f"found {','.join(head)}")
    cols = [head.index(h) for h in need]
    var_cols = [head.index(h) for h in ("var_x", "var_y", "var_theta") if h in head]
    vals, var = [], []
    for ln, r in enumerate(rows[1:], start=2):
        try:
            vals.append([float(r[c]) for c in cols])
            if len(var_cols) == 3:
                var.append([float(r[c]) for c in var_cols])
        except (ValueError, IndexError):
            raise PoseError(f"{path}: line {ln} is not a pose: {','.join(r)!r}") from None
    if not vals:
        raise PoseError(f"{path}: a header but no poses")
    a = np.asarray(vals)
    cov = None
    if var:
        cov = np.zeros((len(var), 3, 3))
        cov[:, [0, 1, 2], [0, 1, 2]] = np.asarray(var)
    try:
        return Poses(a[:, 0], a[:, 1:4], cov)
    except PoseError as e:
        raise PoseError(f"{path}: {e}") from None


def write_poses_csv(path: StrPath, poses: Poses) -> Path:
    """Write a pose file readable by `read_poses_csv` (atomically)."""
    from ulscal.io.files import atomic_write_text

    lines = ["time_s,x_m,y_m,theta_rad" + (",var_x,var_y,var_theta" if poses.cov is not None else "")]
    for k in range(len(poses)):
        row = [repr(float(poses.time_s[k])), *(repr(float(v)) for v in poses.x_world_vehicle[k])]
        if poses.cov is not None:
            row += [repr(float(poses.cov[k, i, i])) for i in range(3)]
        lines.append(",".join(row))
    atomic_write_text(Path(path), "\n".join(lines) + "\n")
    return Path(path)

