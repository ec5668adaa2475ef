"""Pinhole camera with OpenCV lens distortion (radial, tangential, rational).

Frames and units
----------------
* Camera frame: OpenCV, x right, y down, z forward (optical axis), metres.
* Pixels ``q_px = (u, v)``: u right, v down, integer values at pixel centres, so the
  image spans ``[-0.5, width_px - 0.5] x [-0.5, height_px - 0.5]``.
* Normalised image coordinates ``x_n = (x/z, y/z)`` (undistorted, dimensionless) and
  distorted normalised coordinates ``x_d`` (dimensionless, ``x_d = D(x_n)``).

The model (identical to ``cv2.projectPoints`` with the 4, 5 or 8 coefficient vector
``(k1, k2, p1, p2[, k3[, k4, k5, k6]])``)::

    x_n = (X / Z, Y / Z),        r^2 = x^2 + y^2
    R(r^2) = (1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6)
    x_d = x R + 2 p1 x y + p2 (r^2 + 2 x^2)
    y_d = y R + p1 (r^2 + 2 y^2) + 2 p2 x y
    u = fx x_d + cx,   v = fy y_d + cy

Domain and validity (one design for the whole module)
-----------------------------------------------------
The radial map ``r -> r R(r^2)`` is one-to-one only on ``0 <= r < r_fold``, where
``r_fold`` is the first radius at which ``d(r R)/dr`` vanishes or the rational
denominator vanishes (``r_fold = inf`` if neither happens).  Beyond it (e.g. for strong
barrel distortion) the model folds back and a pixel has either no pre-image or a
spurious second one.  The *domain* of the model is therefore the open disc
``|x_n|^2 < r_fold^2`` (`CameraModel.r2_max`).

Every function whose result can be undefined for some input points returns a pair
``(result, valid)``: ``valid`` is a boolean array of the leading shape that is True
exactly where the result is meaningful; the entries of ``result`` where ``valid`` is
False are finite placeholders (zeros; the optical axis for `unproject`), as everywhere in
ulscal (docs/conventions.md): check ``valid``.  No NaN is ever returned.  No such function raises for bad
points, and none emits numpy floating-point warnings.  These are `project`,
`undistort_normalized`, `pixel_to_normalized` and `unproject`.

`distort`, `distort_jacobian` and `project_normalized` are the forward formulas
themselves: they are evaluated for every input and do not check the domain (use
`in_domain` for that); inside the domain they are finite unless the input is so large
that the polynomial overflows.

Shapes are checked on entry (`ulscal.errors.ShapeError`); all functions broadcast over
leading dimensions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ulscal.errors import DegenerateGeometryError, ShapeError
from ulscal.geometry._checks import as_matrices, as_vectors

__all__ = ["CameraModel"]

_EPS = np.finfo(np.float64).eps
_CHUNK = 8192  # points per block in the Newton solver (keeps temporaries in cache)


def _first_positive_root(poly: np.polynomial.Polynomial) -> float:
    """Smallest real positive root of ``poly`` (``inf`` if none).

    Nearly real roots (relative imaginary part below 1e-7, which covers the numerical
    splitting of a double root) count as real, which errs on the side of a smaller
    domain.
    """
    poly = poly.trim()
    if poly.degree() < 1:
        return math.inf
    best = math.inf
    for z in poly.roots():
        if z.real > 0.0 and abs(z.imag) <= 1e-7 * abs(z):
            best = min(best, float(z.real))
    return best


@dataclass(frozen=True)
class CameraModel:
    """Pinhole camera with OpenCV distortion (4, 5 or 8 coefficients).

    Parameters
    ----------
    width_px, height_px : int
        Image size in pixels.
    fx_px, fy_px : float
        Focal lengths in pixels (> 0).
    cx_px, cy_px : float
        Principal point in pixels (pixel-centre convention).
    dist : sequence of float, length 4, 5 or 8
        OpenCV distortion coefficients ``(k1, k2, p1, p2[, k3[, k4, k5, k6]])``; stored
        as a tuple of floats of the given length (missing terms are zero).

    Notes
    -----
    See the module docstring for the equations, the domain (`r2_max`) and the validity
    design.  Skew is not modelled (``K[0, 1] = 0``).
    """

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    dist: tuple = (0.0, 0.0, 0.0, 0.0, 0.0)

    # Derived, cached at construction (not part of equality / hashing).
    _k: tuple = field(init=False, repr=False, compare=False)
    _rational: bool = field(init=False, repr=False, compare=False)
    _distorted: bool = field(init=False, repr=False, compare=False)
    _r2_max: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("width_px", "height_px"):
            val = getattr(self, name)
            if isinstance(val, bool) or int(val) != val or int(val) <= 0:
                raise ValueError(f"{name} must be a positive integer; got {val!r}")
            object.__setattr__(self, name, int(val))
        for name in ("fx_px", "fy_px", "cx_px", "cy_px"):
            val = float(getattr(self, name))
            if not math.isfinite(val):
                raise ValueError(f"{name} must be finite; got {val!r}")
            object.__setattr__(self, name, val)
        if self.fx_px <= 0.0 or self.fy_px <= 0.0:
            raise ValueError(
                f"focal lengths must be positive; got fx_px={self.fx_px}, fy_px={self.fy_px}"
            )
        d = np.asarray(self.dist, dtype=np.float64).ravel()
        if d.size not in (4, 5, 8):
            raise ShapeError(
                f"dist must hold 4, 5 or 8 coefficients (k1, k2, p1, p2[, k3[, k4, k5, k6]]); "
                f"got {d.size}"
            )
        if not np.all(np.isfinite(d)):
            raise ValueError(f"dist must be finite; got {tuple(d)}")
        object.__setattr__(self, "dist", tuple(float(c) for c in d))
        full = np.zeros(8)
        full[: d.size] = d
        k1, k2, p1, p2, k3, k4, k5, k6 = (float(c) for c in full)
        object.__setattr__(self, "_k", (k1, k2, k3, k4, k5, k6, p1, p2))
        object.__setattr__(self, "_rational", bool(k4 or k5 or k6))
        object.__setattr__(self, "_distorted", bool(np.any(full != 0.0)))
        object.__setattr__(self, "_r2_max", self._compute_r2_max())

    # ------------------------------------------------------------------ OpenCV I/O
    @property
    def K(self) -> np.ndarray:
        """Camera matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` (3, 3), pixels."""
        return np.array(
            [[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]]
        )

    @classmethod
    def from_opencv(cls, K, dist, size) -> "CameraModel":
        """Build a model from OpenCV calibration output.

        Parameters
        ----------
        K : array_like, shape (3, 3)
            Camera matrix (pixels), zero skew, last row ``(0, 0, 1)``.
        dist : array_like, 4, 5 or 8 coefficients (any shape, e.g. (1, 5))
            ``(k1, k2, p1, p2[, k3[, k4, k5, k6]])``.  12 or 14 coefficient vectors are
            accepted only if the thin-prism / tilt terms (index >= 8) are all zero.
        size : (int, int)
            Image size ``(width_px, height_px)``, as OpenCV's ``imageSize``.
        """
        K = as_matrices(K, 3, 3, "K")
        if K.ndim != 2:
            raise ShapeError(f"K must have shape (3, 3); got {K.shape}")
        if K[0, 1] != 0.0 or K[1, 0] != 0.0 or not np.array_equal(K[2], [0.0, 0.0, 1.0]):
            raise ValueError(f"K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]; got {K.tolist()}")
        d = np.asarray(dist if dist is not None else np.zeros(5), dtype=np.float64).ravel()
        if d.size == 0:
            d = np.zeros(5)
        if d.size in (12, 14):
            if np.any(d[8:] != 0.0):
                raise ValueError(
                    "thin-prism (s1..s4) and tilt (tau_x, tau_y) distortion terms are not "
                    f"supported; got {d[8:].tolist()}"
                )
            d = d[:8]
        size = tuple(size)
        if len(size) != 2:
            raise ShapeError(f"size must be (width_px, height_px); got {size!r}")
        return cls(
            width_px=size[0],
            height_px=size[1],
            fx_px=K[0, 0],
            fy_px=K[1, 1],
            cx_px=K[0, 2],
            cy_px=K[1, 2],
            dist=tuple(d),
        )

    def to_opencv(self) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(K, dist)``: the (3, 3) camera matrix and the (n,) coefficient array
        (n = 4, 5 or 8, as stored), ready for ``cv2.projectPoints`` and friends."""
        return self.K, np.array(self.dist, dtype=np.float64)

    # ---------------------------------------------------------------------- domain
    def _compute_r2_max(self) -> float:
        r"""First ``s = r^2 > 0`` where the radial map stops being increasing.

        With ``a(s) = 1 + k1 s + k2 s^2 + k3 s^3`` and ``b(s) = 1 + k4 s + k5 s^2 + k6 s^3``
        the radial map is ``g(r) = r a(s) / b(s)`` and

        .. math:: g'(r) = \frac{(a + 2 s a') b - 2 s a b'}{b^2},

        so the fold is the first positive root of the numerator ``N(s)`` or of ``b(s)``.
        """
        k1, k2, k3, k4, k5, k6, _, _ = self._k
        P = np.polynomial.Polynomial
        s = P([0.0, 1.0])
        a = P([1.0, k1, k2, k3])
        b = P([1.0, k4, k5, k6])
        num = (a + 2.0 * s * a.deriv()) * b - 2.0 * s * a * b.deriv()
        return min(_first_positive_root(num), _first_positive_root(b))

    @property
    def r2_max(self) -> float:
        """Squared fold radius ``r_fold^2`` of the distortion model (``inf`` if none).

        The model domain is ``x^2 + y^2 < r2_max`` in undistorted normalised coordinates.
        """
        return self._r2_max

    def in_domain(self, x_n) -> np.ndarray:
        """True where ``x_n`` (..., 2) is finite and inside the one-to-one disc.

        Returns
        -------
        valid : ndarray of bool, shape (...)
            ``isfinite(x_n) & (x^2 + y^2 < r2_max)``.
        """
        x_n = as_vectors(x_n, 2, "x_n")
        with np.errstate(over="ignore", invalid="ignore"):
            r2 = x_n[..., 0] ** 2 + x_n[..., 1] ** 2
            return np.isfinite(r2) & (r2 < self._r2_max)

    # ------------------------------------------------------------------ distortion
    def _radial(self, r2: np.ndarray) -> np.ndarray:
        """Radial factor ``R(r^2)`` (module docstring)."""
        k1, k2, k3, k4, k5, k6, _, _ = self._k
        R = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        if self._rational:
            R = R / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        return R

    def _eval(self, x: np.ndarray, y: np.ndarray, jac: bool):
        """Distortion map and (optionally) its symmetric Jacobian at flat arrays x, y.

        Returns ``(xd, yd)`` or ``(xd, yd, j11, j12, j22)`` (``j21 == j12``).
        """
        k1, k2, k3, k4, k5, k6, p1, p2 = self._k
        xx = x * x
        yy = y * y
        xy = x * y
        r2 = xx + yy
        if self._rational:
            a = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            ib = 1.0 / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)))
            R = a * ib
            if jac:
                da = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
                db = k4 + r2 * (2.0 * k5 + 3.0 * k6 * r2)
                dR = (da - R * db) * ib
        else:
            R = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            if jac:
                dR = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
        xd = x * R + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xx)
        yd = y * R + p1 * (r2 + 2.0 * yy) + 2.0 * p2 * xy
        if not jac:
            return xd, yd
        t = 2.0 * dR
        j11 = R + t * xx + 2.0 * p1 * y + 6.0 * p2 * x
        j12 = t * xy + 2.0 * (p1 * x + p2 * y)
        j22 = R + t * yy + 6.0 * p1 * y + 2.0 * p2 * x
        return xd, yd, j11, j12, j22

    def distort(self, x_n) -> np.ndarray:
        """Apply the OpenCV distortion map ``x_d = D(x_n)``.

        Parameters
        ----------
        x_n : array_like, shape (..., 2)
            Undistorted normalised image coordinates ``(X/Z, Y/Z)``.

        Returns
        -------
        x_d : ndarray, shape (..., 2)
            Distorted normalised coordinates (module docstring for the equations).
            Evaluated everywhere, without a domain check (see `in_domain`).
        """
        x_n = as_vectors(x_n, 2, "x_n")
        return self._forward(x_n, to_px=False)

    def _forward(self, x_n: np.ndarray, to_px: bool) -> np.ndarray:
        """``D(x_n)`` (or ``K D(x_n)`` if ``to_px``) for (..., 2) arrays, in chunks."""
        flat = x_n.reshape(-1, 2)
        out = np.empty(flat.shape)
        fx, fy, cx, cy = self.fx_px, self.fy_px, self.cx_px, self.cy_px
        with np.errstate(all="ignore"):
            for i in range(0, flat.shape[0], _CHUNK):
                j = i + _CHUNK
                xd, yd = self._eval(flat[i:j, 0], flat[i:j, 1], jac=False)
                if to_px:
                    out[i:j, 0] = fx * xd + cx
                    out[i:j, 1] = fy * yd + cy
                else:
                    out[i:j, 0] = xd
                    out[i:j, 1] = yd
        return out.reshape(x_n.shape)

    def distort_jacobian(self, x_n) -> np.ndarray:
        r"""Analytic Jacobian ``dD/dx_n`` of the distortion map.

        With ``R`` the radial factor and ``R' = dR/d(r^2)``:

        .. math::
            \partial x_d/\partial x &= R + 2 x^2 R' + 2 p_1 y + 6 p_2 x \\
            \partial x_d/\partial y = \partial y_d/\partial x &= 2 x y R' + 2 p_1 x + 2 p_2 y \\
            \partial y_d/\partial y &= R + 2 y^2 R' + 6 p_1 y + 2 p_2 x

        Parameters
        ----------
        x_n : array_like, shape (..., 2)

        Returns
        -------
        J : ndarray, shape (..., 2, 2)
            ``J[..., i, j] = d x_d[i] / d x_n[j]``.
        """
        x_n = as_vectors(x_n, 2, "x_n")
        with np.errstate(all="ignore"):
            _, _, j11, j12, j22 = self._eval(x_n[..., 0], x_n[..., 1], jac=True)
        J = np.empty(x_n.shape[:-1] + (2, 2))
        J[..., 0, 0] = j11
        J[..., 0, 1] = j12
        J[..., 1, 0] = j12
        J[..., 1, 1] = j22
        return J

    def undistort_normalized(
        self, x_d, *, max_iter: int = 50, tol: float = 1e-12
    ) -> tuple[np.ndarray, np.ndarray]:
        r"""Invert the distortion: solve ``D(x_n) = x_d`` for ``x_n`` in the domain.

        Damped Newton iteration on :math:`F(x) = D(x) - x_d` with the analytic Jacobian
        (`distort_jacobian`):

        .. math:: x \leftarrow x - t\, J(x)^{-1} F(x),

        starting at :math:`x = x_d / R(|x_d|^2)` (the first step of OpenCV's fixed-point
        iteration; :math:`x_d` where :math:`R \le 0`), pulled into the domain if needed.
        The step length starts at ``t = min(1, t_b / 2)``, where ``t_b`` is the step that
        would reach the domain boundary ``|x|^2 = r2_max``, and is halved (backtracking, at
        most 30 times) until the Armijo condition :math:`|F(x_t)|^2 \le (1 - 10^{-4} t) |F(x)|^2` holds.
        Each point stops when

        * ``|F| <= 4 eps (1 + |x_d|)`` (rounding level, about 1e-15): converged;
        * a full step no longer reduces an already small ``|F| <= tol (1 + |x_d|)``
          (rounding floor): converged;
        * the line search fails, or in five iterations ``|F|^2`` failed to halve
          (no solution, e.g. a pixel beyond the fold of strong barrel distortion), or
          ``max_iter`` is reached: converged only if ``|F| <= tol (1 + |x_d|)``.

        The map and its Jacobian are evaluated once per accepted step; converged points
        leave the active set; the input is processed in cache-sized chunks.

        Parameters
        ----------
        x_d : array_like, shape (..., 2)
            Distorted normalised coordinates.
        max_iter : int
            Maximum number of Newton iterations.
        tol : float
            Acceptance tolerance on the final residual ``|D(x_n) - x_d|``, relative to
            ``1 + |x_d|`` (normalised units).

        Returns
        -------
        x_n : ndarray, shape (..., 2)
            Undistorted normalised coordinates; zeros where not ``valid``.
        valid : ndarray of bool, shape (...)
            Input finite, iteration converged within ``tol`` and solution inside the
            domain (``|x_n|^2 < r2_max``).
        """
        x_d = as_vectors(x_d, 2, "x_d")
        lead = x_d.shape[:-1]
        flat = x_d.reshape(-1, 2)
        n = flat.shape[0]
        out = np.empty((n, 2))
        valid = np.empty(n, dtype=bool)
        if not self._distorted:
            valid[:] = np.isfinite(flat).all(axis=1)
            out[:] = np.where(valid[:, None], flat, 0.0)
            return out.reshape(lead + (2,)), valid.reshape(lead)
        with np.errstate(all="ignore"):
            for i in range(0, n, _CHUNK):
                j = min(n, i + _CHUNK)
                X, Y, ok = self._undistort_chunk(flat[i:j, 0], flat[i:j, 1], max_iter, tol)
                out[i:j, 0] = X
                out[i:j, 1] = Y
                valid[i:j] = ok
        return out.reshape(lead + (2,)), valid.reshape(lead)

    def _undistort_chunk(self, U, V, max_iter, tol):
        """Newton solve of ``D(x, y) = (U, V)`` for flat arrays; see `undistort_normalized`.

        Returns ``(X, Y, valid)`` with zeros where not valid.  Call under ``np.errstate``.
        """
        n = U.size
        X = np.full(n, np.nan)
        Y = np.full(n, np.nan)
        conv = np.zeros(n, dtype=bool)
        r2_max = self._r2_max
        bounded = math.isfinite(r2_max)

        idx = np.flatnonzero(np.isfinite(U) & np.isfinite(V))
        tx = U[idx]
        ty = V[idx]
        scale = 1.0 + np.hypot(tx, ty)
        stop2 = (4.0 * _EPS * scale) ** 2
        tol2 = (tol * scale) ** 2
        # Initial guess: undo the radial factor at the distorted radius (one step of
        # OpenCV's fixed-point iteration), where that factor is positive.
        rad = self._radial(tx * tx + ty * ty)
        rad = np.where(rad > 0.0, rad, 1.0)
        x = tx / rad
        y = ty / rad
        if bounded:  # start inside the domain
            r2 = x * x + y * y
            shrink = np.sqrt(np.minimum(1.0, 0.81 * r2_max / np.maximum(r2, 1e-300)))
            x *= shrink
            y *= shrink
        xd, yd, j11, j12, j22 = self._eval(x, y, jac=True)
        fx = xd - tx
        fy = yd - ty
        n2 = fx * fx + fy * fy
        slow = np.zeros(idx.size, dtype=np.int8)
        st = [idx, tx, ty, x, y, fx, fy, n2, j11, j12, j22, stop2, tol2, slow]

        def retire(sel):
            """Store the points ``sel`` (bool mask over the active set) and drop them."""
            idx, x, y, n2, tol2 = st[0], st[3], st[4], st[7], st[12]
            gi = idx[sel]
            X[gi] = x[sel]
            Y[gi] = y[sel]
            conv[gi] = n2[sel] <= tol2[sel]
            keep = ~sel
            st[:] = [a[keep] for a in st]

        for _ in range(max_iter):
            n2, stop2, slow = st[7], st[11], st[13]
            done = (n2 <= stop2) | ~np.isfinite(n2) | (slow >= 5)
            if done.any():
                retire(done)
            idx, tx, ty, x, y, fx, fy, n2, j11, j12, j22, stop2, tol2, slow = st
            m = idx.size
            if m == 0:
                break
            det = j11 * j22 - j12 * j12
            dx = (j12 * fy - j22 * fx) / det
            dy = (j12 * fx - j11 * fy) / det
            t = np.ones(m)
            if bounded:
                # Largest step keeping |x + t d|^2 < r2_max: a t^2 + 2 b t + c = 0.
                a = dx * dx + dy * dy
                b = x * dx + y * dy
                c = x * x + y * y - r2_max
                tb = (np.sqrt(np.maximum(b * b - a * c, 0.0)) - b) / a
                np.minimum(t, 0.5 * tb, out=t, where=np.isfinite(tb))
            old_n2 = n2.copy()
            # Full-length trial on the whole active set (boolean-mask updates) ...
            xt = x + t * dx
            yt = y + t * dy
            xdt, ydt, a11, a12, a22 = self._eval(xt, yt, jac=True)
            gx = xdt - tx
            gy = ydt - ty
            g2 = gx * gx + gy * gy
            acc = g2 <= (1.0 - 1e-4 * t) * n2
            if bounded:
                acc &= xt * xt + yt * yt < r2_max
            for dst, src in ((x, xt), (y, yt), (fx, gx), (fy, gy), (n2, g2),
                             (j11, a11), (j12, a12), (j22, a22)):
                np.copyto(dst, src, where=acc)
            rej = ~acc
            # A step that does not reduce an already small residual: rounding floor
            # reached; those points stop.
            floor = rej & (n2 <= tol2)
            slow[floor] = 100
            pend = np.flatnonzero(rej & ~floor)
            # ... then backtracking on the few rejected points.
            for _ls in range(30):
                if pend.size == 0:
                    break
                t[pend] *= 0.5
                tp = t[pend]
                xt = x[pend] + tp * dx[pend]
                yt = y[pend] + tp * dy[pend]
                xdt, ydt, a11, a12, a22 = self._eval(xt, yt, jac=True)
                gx = xdt - tx[pend]
                gy = ydt - ty[pend]
                g2 = gx * gx + gy * gy
                acc = g2 <= (1.0 - 1e-4 * tp) * n2[pend]
                if bounded:
                    acc &= xt * xt + yt * yt < r2_max
                s = pend[acc]
                x[s], y[s] = xt[acc], yt[acc]
                fx[s], fy[s], n2[s] = gx[acc], gy[acc], g2[acc]
                j11[s], j12[s], j22[s] = a11[acc], a12[acc], a22[acc]
                pend = pend[~acc]
            slow[pend] = 100  # line search failed
            slow += n2 > 0.5 * old_n2
        if st[0].size:
            retire(np.ones(st[0].size, dtype=bool))

        valid = conv & np.isfinite(X) & np.isfinite(Y)
        if bounded:
            valid &= X * X + Y * Y < r2_max
        X[~valid] = 0.0
        Y[~valid] = 0.0
        return X, Y, valid

    # ------------------------------------------------------------------ projection
    def project_normalized(self, x_n) -> np.ndarray:
        """Pixels of undistorted normalised coordinates: ``q = (fx x_d + cx, fy y_d + cy)``
        with ``x_d = D(x_n)``.

        Parameters
        ----------
        x_n : array_like, shape (..., 2)

        Returns
        -------
        q_px : ndarray, shape (..., 2)
            Pure formula, no domain check (see `in_domain` / `project`).
        """
        x_n = as_vectors(x_n, 2, "x_n")
        return self._forward(x_n, to_px=True)

    def project(self, p_cam) -> tuple[np.ndarray, np.ndarray]:
        """Project camera-frame points to pixels.

        ``x_n = (X/Z, Y/Z)``, ``q_px = K D(x_n)`` (module docstring).

        Parameters
        ----------
        p_cam : array_like, shape (..., 3)
            Points in the camera frame, metres.

        Returns
        -------
        q_px : ndarray, shape (..., 2)
            Pixels; zeros where not ``valid``.
        valid : ndarray of bool, shape (...)
            ``Z > 0``, ``x_n`` inside the model domain (``|x_n|^2 < r2_max``) and the
            pixel finite (no overflow).  Image bounds are *not* checked.
        """
        p_cam = as_vectors(p_cam, 3, "p_cam")
        lead = p_cam.shape[:-1]
        flat = p_cam.reshape(-1, 3)
        n = flat.shape[0]
        out = np.empty((n, 2))
        valid = np.empty(n, dtype=bool)
        fx, fy, cx, cy, r2_max = self.fx_px, self.fy_px, self.cx_px, self.cy_px, self._r2_max
        with np.errstate(all="ignore"):
            for i in range(0, n, _CHUNK):
                j = i + _CHUNK
                z = flat[i:j, 2]
                x = flat[i:j, 0] / z
                y = flat[i:j, 1] / z
                r2 = x * x + y * y
                xd, yd = self._eval(x, y, jac=False)
                u = fx * xd + cx
                v = fy * yd + cy
                ok = (z > 0.0) & (r2 < r2_max) & np.isfinite(u) & np.isfinite(v)
                out[i:j, 0] = np.where(ok, u, 0.0)
                out[i:j, 1] = np.where(ok, v, 0.0)
                valid[i:j] = ok
        return out.reshape(lead + (2,)), valid.reshape(lead)

    def pixel_to_normalized(self, q_px, **kw) -> tuple[np.ndarray, np.ndarray]:
        """Undistorted normalised coordinates of pixels.

        ``x_d = ((u - cx) / fx, (v - cy) / fy)``, then ``x_n = D^{-1}(x_d)``
        (`undistort_normalized`, whose keyword arguments ``kw`` are passed on).

        Parameters
        ----------
        q_px : array_like, shape (..., 2)

        Returns
        -------
        x_n : ndarray, shape (..., 2)
            zeros where not ``valid``.
        valid : ndarray of bool, shape (...)
        """
        q_px = as_vectors(q_px, 2, "q_px")
        x_d = np.empty(q_px.shape)
        with np.errstate(all="ignore"):
            x_d[..., 0] = (q_px[..., 0] - self.cx_px) / self.fx_px
            x_d[..., 1] = (q_px[..., 1] - self.cy_px) / self.fy_px
        return self.undistort_normalized(x_d, **kw)

    def unproject(self, q_px, **kw) -> tuple[np.ndarray, np.ndarray]:
        """Unit viewing rays of pixels, camera frame.

        ``d_cam = (x, y, 1) / sqrt(x^2 + y^2 + 1)`` with ``(x, y)`` from
        `pixel_to_normalized`.

        Parameters
        ----------
        q_px : array_like, shape (..., 2)

        Returns
        -------
        d_cam : ndarray, shape (..., 3)
            Unit ray directions (z > 0); zeros where not ``valid``.
        valid : ndarray of bool, shape (...)
        """
        x_n, valid = self.pixel_to_normalized(q_px, **kw)
        d = np.empty(x_n.shape[:-1] + (3,))
        x, y = x_n[..., 0], x_n[..., 1]
        with np.errstate(all="ignore"):
            # Scaled by m = max(|x|, |y|, 1) so that huge (valid) x_n cannot overflow.
            m = np.maximum(np.maximum(np.abs(x), np.abs(y)), 1.0)
            xs, ys, zs = x / m, y / m, 1.0 / m
            inv = 1.0 / np.sqrt(xs * xs + ys * ys + zs * zs)
            d[..., 0] = xs * inv
            d[..., 1] = ys * inv
            d[..., 2] = zs * inv
        return d, valid

    def fov_deg(self) -> tuple[float, float]:
        """Horizontal and vertical field of view, degrees, including distortion.

        The angle between the viewing rays (`unproject`) of the midpoints of the left and
        right image edges, ``(-0.5, (H-1)/2)`` and ``(W-0.5, (H-1)/2)``, and of the top and
        bottom edges, ``((W-1)/2, -0.5)`` and ``((W-1)/2, H-0.5)``:
        ``atan2(|a x b|, a . b)``.

        Returns
        -------
        (hfov_deg, vfov_deg) : tuple of float

        Raises
        ------
        DegenerateGeometryError
            If an edge midpoint lies outside the invertible region of the model (beyond
            the fold of the distortion): this scalar summary has no per-point mask.
        """
        w, h = self.width_px, self.height_px
        um, vm = (w - 1) / 2.0, (h - 1) / 2.0
        q = np.array([[-0.5, vm], [w - 0.5, vm], [um, -0.5], [um, h - 0.5]])
        d, valid = self.unproject(q)
        if not np.all(valid):
            raise DegenerateGeometryError(
                f"image edge midpoints {q[~valid].tolist()} (px) cannot be undistorted: "
                f"they lie beyond the fold radius of the distortion model {self.dist}"
            )

        def angle(a, b):
            return math.degrees(math.atan2(np.linalg.norm(np.cross(a, b)), float(a @ b)))

        return angle(d[0], d[1]), angle(d[2], d[3])
