r"""Dead reckoning: an EKF fusing DVL body velocities and compass heading into SE(2) poses.

This is the *transformations history* of seed 001's Fig. 2: time-stamped vehicle poses
``x_world_vehicle = (x_m, y_m, theta_rad)`` with a covariance, from which the acoustic images are
motion-compensated and the priors of scan matching are taken (`ulscal.msis.matching`).

State (7): ``s = (x, y, θ, ω, b_u, b_v, β)`` — the vehicle pose in the world (m, m, rad), its yaw
rate ω (rad/s), the DVL's velocity bias ``(b_u, b_v)`` (m/s, body frame) and the compass bias β
(rad). The biases are constants with a prior (`EkfNoise`): without an absolute position fix they
are not observable, but carrying them makes the covariance honest — the position uncertainty then
grows as ``t · σ_b`` (the bias) beside ``σ_v sqrt(t dt)`` (the white noise), and the heading's as
the compass bias (the relative heading between two times, in `DeadReckoningTrack.relative`, does
not carry it).

Prediction from sample ``k−1`` to ``k`` (``dt = t_k − t_{k−1}``), with the mean measured body
velocity ``ū = (v_{k−1} + v_k)/2`` (the trapezoidal rule of the simulator's dead reckoning) and
``φ = θ + ω dt/2`` (the mid-interval heading)::

    (x, y) += dt · R(φ) (ū − b),   θ += ω dt,   ω, b, β unchanged

process noise: ``dt² σ_v² I`` on (x, y) — ``σ_v²`` rather than the ``σ_v²/2`` of a mean of two
samples, because consecutive trapezoids share a sample and their errors add up to a random walk
of ``σ_v² dt t`` —, and a white yaw acceleration of density ``σ_α²`` on (θ, ω)
(``q dt³/3, q dt²/2, q dt``). Update with the compass: ``z = θ + β + n``, ``n ~ N(0, σ_c²)``,
innovation wrapped to (−π, π]. The first compass reading initialises θ (the prior of θ is wide,
so the first update gives ``θ̂₀ = z₀`` with ``Cov(θ, β) = −σ_β²``).

Cross-covariances between two times ``a < b`` are kept implicitly: the filter's error obeys
``e_k = A_k e_{k−1} + (noise of step k)``, ``A_k = (I − K_k H) F_k``, so
``Cov(e_b, e_a) = A_b ⋯ A_{a+1} P_a`` (`DeadReckoningTrack.relative`): the covariance of the
relative pose ``x_ab = ⊖ x_a ⊕ x_b`` is exact to first order, without the large (and mostly
common) absolute uncertainty of either pose.

A recording without navigation is a static vehicle: `static_track` (zero motion, the sonar frame
is the world frame).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ulscal.geometry.se2 import ominus, ominus_jacobian, oplus, oplus_jacobians, wrap_angle
from ulscal.msis.beams import MsisError
from ulscal.msis.poses import PoseCoverageError, Poses, read_poses_csv

if TYPE_CHECKING:
    from _typeshed import StrPath
    from numpy.typing import ArrayLike

__all__ = ["NavError", "EkfNoise", "DeadReckoningTrack", "ekf_dead_reckoning", "dead_reckoning_from_log",
           "static_track", "track_from_poses", "read_nav_csv", "write_dvl_csv", "check_covers", "N_STATE"]

#: Size of the EKF state ``(x, y, θ, ω, b_u, b_v, β)``.
N_STATE = 7
_X, _Y, _T, _W, _BU, _BV, _B = range(N_STATE)


class NavError(MsisError):
    """A navigation log that cannot be used (columns, order, too few samples)."""


@dataclass(frozen=True)
class EkfNoise:
    """Noise model of the dead-reckoning EKF (module doc).

    Attributes
    ----------
    dvl_sigma_m_s : float
        White noise of one DVL velocity sample, per axis, m/s.
    dvl_bias_sigma_m_s : float
        Prior 1-σ of the DVL's constant velocity bias, per axis, m/s.
    compass_sigma_rad : float
        White noise of one compass sample, rad.
    compass_bias_sigma_rad : float
        Prior 1-σ of the compass's constant bias, rad.
    yaw_accel_sigma_rad_s2 : float
        Density of the white yaw acceleration, rad/s² per sqrt(Hz).
    yaw_rate_sigma_rad_s : float
        Prior 1-σ of the initial yaw rate, rad/s.
    sigma_xy0_m : float
        Prior 1-σ of the start position, per axis, m.

    The defaults are the simulator's sensors (`ulscal.sim.msis.DeadReckoningNoise`: 0.02 m/s at
    5 Hz, 0.5°) with bias priors of 5 mm/s and 1° (its biases are (4, −3) mm/s and 1°).
    """

    dvl_sigma_m_s: float = 0.02
    dvl_bias_sigma_m_s: float = 0.005
    compass_sigma_rad: float = math.radians(0.5)
    compass_bias_sigma_rad: float = math.radians(1.0)
    yaw_accel_sigma_rad_s2: float = 0.05
    yaw_rate_sigma_rad_s: float = 0.2
    sigma_xy0_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("dvl_sigma_m_s", "dvl_bias_sigma_m_s", "compass_sigma_rad", "compass_bias_sigma_rad",
                     "yaw_accel_sigma_rad_s2", "yaw_rate_sigma_rad_s", "sigma_xy0_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise NavError(f"EkfNoise.{name} must be finite and ≥ 0, got {v}")
        if self.compass_sigma_rad <= 0:
            raise NavError("EkfNoise.compass_sigma_rad must be > 0 (the compass update divides by it)")


@dataclass(frozen=True, eq=False)
class DeadReckoningTrack:
    """The EKF's estimates at its sample times, with what is needed for relative covariances.

    Attributes
    ----------
    time_s : (M,) float64
        Sample times, s (strictly increasing).
    state : (M, 7) float64
        ``(x_m, y_m, theta_rad, omega_rad_s, b_u_m_s, b_v_m_s, beta_rad)``, vehicle in the world.
    cov : (M, 7, 7) float64
        State covariance.
    transition : (M, 7, 7) float64
        ``A_k = (I − K_k H) F_k``, the error propagation from sample k−1 to k (``A_0 = I``).
    source : str
        ``"ekf"``, ``"static"`` or ``"poses"`` (a pose file: no filter, `track_from_poses`).
    """

    time_s: np.ndarray
    state: np.ndarray
    cov: np.ndarray
    transition: np.ndarray
    source: str = "ekf"

    def __len__(self) -> int:
        return int(self.time_s.size)

    @property
    def static(self) -> bool:
        return self.source == "static"

    def poses(self) -> Poses:
        """The vehicle poses ``x_world_vehicle`` (M, 3) with their 3×3 covariances."""
        return Poses(self.time_s, self.state[:, :3], self.cov[:, :3, :3])

    def covers(self, t_s: ArrayLike) -> bool:
        return self.poses().covers(t_s)

    def _index(self, t: float) -> int:
        return int(np.clip(np.argmin(np.abs(self.time_s - t)), 0, len(self) - 1))

    def relative(self, t_a_s: float, t_b_s: float, x_vehicle_sonar: ArrayLike = (0.0, 0.0, 0.0)
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Relative pose of the sonar at ``t_b`` in the sonar frame at ``t_a``, and its covariance.

        ``x_ab = ⊖ (x_wv(t_a) ⊕ m) ⊕ (x_wv(t_b) ⊕ m)`` with ``m = x_vehicle_sonar``; the means are
        interpolated at the times, the covariance is that of the nearest samples, with their
        cross-covariance (module doc).

        Returns
        -------
        x_ab : (3,) float64
        cov_ab : (3, 3) float64
            m², m·rad, rad².

        Raises
        ------
        PoseCoverageError
            A time outside the track.
        """
        m = np.asarray(x_vehicle_sonar, dtype=np.float64)
        p = self.poses()
        xa, xb = p.at(np.array([t_a_s, t_b_s]))
        ka, kb = self._index(t_a_s), self._index(t_b_s)
        swap = kb < ka
        k0, k1 = (kb, ka) if swap else (ka, kb)
        phi = np.eye(N_STATE)
        for k in range(k0 + 1, k1 + 1):
            phi = self.transition[k] @ phi
        p00 = self.cov[k0, :3, :3]
        p11 = self.cov[k1, :3, :3]
        p10 = (phi @ self.cov[k0])[:3, :3]          # Cov(e_k1, e_k0)
        if swap:
            paa, pbb, pba = p11, p00, p10.T
        else:
            paa, pbb, pba = p00, p11, p10
        # vehicle-to-vehicle relative pose and its Jacobians
        inv_a = ominus(xa)
        x_vv = oplus(inv_a, xb)
        j1, j2 = oplus_jacobians(inv_a, xb)
        ja = j1 @ ominus_jacobian(xa)
        jb = j2
        c = ja @ paa @ ja.T + jb @ pbb @ jb.T + jb @ pba @ ja.T + ja @ pba.T @ jb.T
        # the sonar mounting: x_ss = ⊖m ⊕ x_vv ⊕ m
        inv_m = ominus(m)
        left = oplus(inv_m, x_vv)
        x_ss = oplus(left, m)
        _, jl = oplus_jacobians(inv_m, x_vv)
        jr, _ = oplus_jacobians(left, m)
        jm = jr @ jl
        c = jm @ c @ jm.T
        return x_ss, 0.5 * (c + c.T)


def _predict_jacobian(s: np.ndarray, u: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """F (7×7) and the predicted state for one step with mean body velocity ``u`` (2,)."""
    th, w = s[_T], s[_W]
    phi = th + 0.5 * w * dt
    c, sn = math.cos(phi), math.sin(phi)
    uu, vv = u[0] - s[_BU], u[1] - s[_BV]
    dx = dt * (c * uu - sn * vv)
    dy = dt * (sn * uu + c * vv)
    out = s.copy()
    out[_X] += dx
    out[_Y] += dy
    out[_T] = th + w * dt
    F = np.eye(N_STATE)
    F[_X, _T], F[_Y, _T] = -dy, dx
    F[_X, _W], F[_Y, _W] = -dy * 0.5 * dt, dx * 0.5 * dt
    F[_X, _BU], F[_X, _BV] = -dt * c, dt * sn
    F[_Y, _BU], F[_Y, _BV] = -dt * sn, -dt * c
    F[_T, _W] = dt
    return out, F


def ekf_dead_reckoning(time_s: ArrayLike, u_m_s: ArrayLike, v_m_s: ArrayLike, heading_rad: ArrayLike, *,
                       xy0_m: tuple[float, float] = (0.0, 0.0), noise: EkfNoise | None = None
                       ) -> DeadReckoningTrack:
    """Fuse DVL body velocities and compass headings into poses with covariance (module doc).

    Parameters
    ----------
    time_s : (M,) array_like
        Sample times, s, strictly increasing (DVL and compass sampled together).
    u_m_s, v_m_s : (M,) array_like
        Measured body velocities, forward and starboard, m/s.
    heading_rad : (M,) array_like
        Compass heading of the vehicle's x axis in the world, rad (from x toward y).
    xy0_m : (2,) array_like
        Start position in the world, m (the compass gives the start heading).
    noise : EkfNoise, optional

    Returns
    -------
    DeadReckoningTrack

    Raises
    ------
    NavError
        Arrays of other lengths, non-finite values, times that do not increase, fewer than 2 samples.
    """
    nz = noise or EkfNoise()
    t = np.asarray(time_s, dtype=np.float64)
    u = np.asarray(u_m_s, dtype=np.float64)
    v = np.asarray(v_m_s, dtype=np.float64)
    z = np.asarray(heading_rad, dtype=np.float64)
    if t.ndim != 1 or not (u.shape == v.shape == z.shape == t.shape):
        raise NavError(f"time_s, u_m_s, v_m_s, heading_rad must be (M,) each; got {t.shape}, {u.shape}, {v.shape}, "
                       f"{z.shape}")
    if t.size < 2:
        raise NavError(f"dead reckoning needs at least 2 samples, got {t.size}")
    if not all(np.all(np.isfinite(a)) for a in (t, u, v, z)):
        raise NavError("the navigation samples have non-finite values")
    if np.any(np.diff(t) <= 0):
        k = int(np.argmax(np.diff(t) <= 0))
        raise NavError(f"navigation times must increase strictly; sample {k + 1} ({t[k + 1]:.6f} s) does not")
    m = t.size
    S = np.zeros((m, N_STATE))
    P = np.zeros((m, N_STATE, N_STATE))
    A = np.zeros((m, N_STATE, N_STATE))
    H = np.zeros(N_STATE)
    H[_T] = H[_B] = 1.0
    r = nz.compass_sigma_rad ** 2
    q = nz.yaw_accel_sigma_rad_s2 ** 2
    qv = nz.dvl_sigma_m_s ** 2

    def update(s: np.ndarray, p: np.ndarray, zk: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        innov = float(wrap_angle(zk - s[_T] - s[_B]))
        ph = p @ H
        sk = float(H @ ph) + r
        k = ph / sk
        s = s + k * innov
        s[_T] = float(wrap_angle(s[_T]))
        ikh = np.eye(N_STATE) - np.outer(k, H)
        p = ikh @ p @ ikh.T + r * np.outer(k, k)   # Joseph form
        return s, 0.5 * (p + p.T), ikh

    s = np.zeros(N_STATE)
    s[_X], s[_Y] = float(xy0_m[0]), float(xy0_m[1])
    s[_T] = z[0]
    p = np.diag([nz.sigma_xy0_m ** 2, nz.sigma_xy0_m ** 2, 1.0e2, nz.yaw_rate_sigma_rad_s ** 2,
                 nz.dvl_bias_sigma_m_s ** 2, nz.dvl_bias_sigma_m_s ** 2, nz.compass_bias_sigma_rad ** 2])
    s, p, _ = update(s, p, z[0])
    S[0], P[0], A[0] = s, p, np.eye(N_STATE)
    for k in range(1, m):
        dt = t[k] - t[k - 1]
        ubar = 0.5 * np.array([u[k - 1] + u[k], v[k - 1] + v[k]])
        s_pred, F = _predict_jacobian(s, ubar, dt)
        Q = np.zeros((N_STATE, N_STATE))
        Q[_X, _X] = Q[_Y, _Y] = qv * dt * dt
        Q[_T, _T], Q[_T, _W], Q[_W, _T], Q[_W, _W] = q * dt ** 3 / 3, q * dt ** 2 / 2, q * dt ** 2 / 2, q * dt
        p_pred = F @ p @ F.T + Q
        s, p, ikh = update(s_pred, p_pred, z[k])
        S[k], P[k], A[k] = s, p, ikh @ F
    return DeadReckoningTrack(t, S, P, A, "ekf")


def dead_reckoning_from_log(log: dict[str, Any], *, xy0_m: tuple[float, float] = (0.0, 0.0), noise: EkfNoise | None = None) -> DeadReckoningTrack:
    """`ekf_dead_reckoning` on a sensor log ``{"time_s", "u_m_s", "v_m_s", "heading_rad"}`` — the
    simulator's ``SimResult.dvl`` or `read_nav_csv` of a DVL file."""
    try:
        return ekf_dead_reckoning(log["time_s"], log["u_m_s"], log["v_m_s"], log["heading_rad"], xy0_m=xy0_m,
                                  noise=noise)
    except KeyError as e:
        raise NavError(f"a DVL/compass log needs time_s, u_m_s, v_m_s and heading_rad; {e} is missing") from None


def static_track(t0_s: float, t1_s: float, x_world_vehicle: ArrayLike = (0.0, 0.0, 0.0)) -> DeadReckoningTrack:
    """A vehicle that does not move over ``[t0_s, t1_s]`` (a recording without navigation): zero
    covariance, the relative pose of any two times is exactly zero."""
    t = np.array([float(t0_s), max(float(t1_s), float(t0_s) + 1e-6)])
    s = np.zeros((2, N_STATE))
    s[:, :3] = np.asarray(x_world_vehicle, dtype=np.float64)
    return DeadReckoningTrack(t, s, np.zeros((2, N_STATE, N_STATE)), np.broadcast_to(np.eye(N_STATE), (2, 7, 7)).copy(),
                              "static")


def track_from_poses(poses: Poses, *, default_sigma: tuple[float, float, float] = (0.05, 0.05, math.radians(1.0))
                     ) -> DeadReckoningTrack:
    """A track from a pose file (no sensor samples): the poses as given; each pose's covariance
    from the file, else ``default_sigma`` (m, m, rad) per axis. Nothing is known of their
    correlation, so the errors of two samples are taken as independent (``A_k = 0``): the
    covariance of a relative pose is about the sum of the two (conservative for a random walk,
    whose relative error is only the growth between the two times)."""
    m = len(poses)
    s = np.zeros((m, N_STATE))
    s[:, :3] = poses.x_world_vehicle
    c = np.zeros((m, N_STATE, N_STATE))
    if poses.cov is not None:
        c[:, :3, :3] = poses.cov
    else:
        c[:, :3, :3] = np.diag(np.square(default_sigma))
    return DeadReckoningTrack(poses.time_s, s, c, np.zeros((m, N_STATE, N_STATE)), "poses")


_DVL_COLUMNS = ("time_s", "u_m_s", "v_m_s", "heading_rad")


def read_nav_csv(path: StrPath, *, noise: EkfNoise | None = None, xy0_m: tuple[float, float] = (0.0, 0.0)
                 ) -> DeadReckoningTrack:
    """Read a navigation file: a DVL/compass log (``time_s,u_m_s,v_m_s,heading_rad``: fused by the
    EKF) or a pose file (``time_s,x_m,y_m,theta_rad[,var_*]``, `ulscal.msis.poses`).

    Raises
    ------
    NavError, PoseError
        The file cannot be read or has neither layout.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise NavError(f"{path}: cannot read the navigation file ({e})") from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise NavError(f"{path}: an empty navigation file")
    try:
        head = [h.strip() for h in next(csv.reader(lines[:1]))]
        body = list(csv.reader(lines[1:]))
    except csv.Error as e:                      # e.g. a field larger than the csv module's limit
        raise NavError(f"{path}: not a navigation file (CSV: {e})") from None
    if all(c in head for c in _DVL_COLUMNS):
        cols = [head.index(c) for c in _DVL_COLUMNS]
        vals = []
        for ln, r in enumerate(body, start=2):
            try:
                vals.append([float(r[c]) for c in cols])
            except (ValueError, IndexError):
                raise NavError(f"{path}: line {ln} is not a DVL/compass sample: {','.join(r)!r}") from None
        a = np.asarray(vals, dtype=np.float64).reshape(-1, 4)
        try:
            return ekf_dead_reckoning(a[:, 0], a[:, 1], a[:, 2], a[:, 3], xy0_m=xy0_m, noise=noise)
        except NavError as e:
            raise NavError(f"{path}: {e}") from None
    if all(c in head for c in ("time_s", "x_m", "y_m", "theta_rad")):
        return track_from_poses(read_poses_csv(path))
    raise NavError(f"{path}: the header must name {','.join(_DVL_COLUMNS)} (a DVL/compass log) or "
                   f"time_s,x_m,y_m,theta_rad (poses); found {','.join(head)}")


def write_dvl_csv(path: StrPath, log: dict[str, Any]) -> Path:
    """Write a DVL/compass log (the simulator's ``SimResult.dvl``) readable by `read_nav_csv`."""
    from ulscal.io.files import atomic_write_text

    rows = [",".join(_DVL_COLUMNS)]
    cols = [np.asarray(log[c], dtype=np.float64) for c in _DVL_COLUMNS]
    for k in range(cols[0].size):
        rows.append(",".join(repr(float(c[k])) for c in cols))
    atomic_write_text(Path(path), "\n".join(rows) + "\n")
    return Path(path)


def check_covers(track: DeadReckoningTrack, t_s: ArrayLike, what: str) -> None:
    """Raise `PoseCoverageError` if ``track`` does not cover the times ``t_s`` of ``what``."""
    t = np.asarray(t_s, dtype=np.float64)
    if track.static or track.covers(t):
        return
    raise PoseCoverageError(f"the navigation covers {track.time_s[0]:.3f}–{track.time_s[-1]:.3f} s, {what} "
                            f"{t.min():.3f}–{t.max():.3f} s: give navigation over the whole recording (same clock)")

