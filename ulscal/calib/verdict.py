"""A quality verdict for an intrinsics calibration: PASS, WARN or FAIL, each with its reasons.

`intrinsics_verdict` judges an `IntrinsicsResult` by six criteria, each against a WARN and a
FAIL limit of `IntrinsicsThresholds` (the defaults below; ``--thresholds FILE`` of
``ulscal calibrate intrinsics`` overrides any of them). The verdict is the worst of the six;
every criterion that is not PASS gives a reason that names the figure, its limit and what to do.

=========================  ==========================================================  ==========  ==========
criterion                  figure                                                      WARN        FAIL
=========================  ==========================================================  ==========  ==========
views used                 views left after outlier rejection                          < 10        < 6
reprojection RMS           true RMS over all corners, px                               > 0.5       > 1.0
held-out / train RMS       held-out RMS (pose-only refit) over the training RMS;       > 1.5       > 2.5
                           no held-out split at all is a WARN
image coverage             fraction of the coverage grid's cells holding a corner      < 0.55      < 0.35
board tilt spread          tilt of the board normals in their least-tilted direction,  < 10°       < 5°
                           ``asin(sqrt(λ_min(mean(t tᵀ))))`` with ``t`` the normal's
                           (x, y) in the camera frame: head-on views, or views all
                           tilted about one axis, leave f and the principal point
                           poorly constrained
undetermined distortion    a free distortion term whose σ exceeds its magnitude and    > 1 px      > 5 px
                           whose ±σ moves an image corner by more than the limit
                           (`distortion_corner_effect_px`)
projection uncertainty     largest σ over a 16 × 12 grid of the image of a point at    > 2 px      > 5 px
                           ``working_distance_m`` (1 m), `projection_uncertainty`
=========================  ==========================================================  ==========  ==========

On the real 25-view 9 × 6 set of ``../shared`` every criterion passes (tilt spread 13°,
coverage 65 %, projection σ ≤ 1.6 px); three 202 × 151 copies fail on views, tilt spread,
distortion and projection uncertainty.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields

import numpy as np

from ulscal.calib.errors import CalibrationError

__all__ = ["IntrinsicsThresholds", "IntrinsicsVerdict", "intrinsics_verdict", "board_tilt_spread_deg",
           "VERDICTS", "exit_code_of"]

#: Verdicts, best first.
VERDICTS = ("PASS", "WARN", "FAIL")


@dataclass(frozen=True)
class IntrinsicsThresholds:
    """WARN and FAIL limits of `intrinsics_verdict` (module docstring). ``*_min_*`` limits are
    lower bounds, the others upper bounds; ``working_distance_m`` is where the projection
    uncertainty is evaluated (and its lateral error stated)."""

    views_min_warn: float = 10.0
    views_min_fail: float = 6.0
    rms_px_warn: float = 0.5
    rms_px_fail: float = 1.0
    holdout_ratio_warn: float = 1.5
    holdout_ratio_fail: float = 2.5
    coverage_min_warn: float = 0.55
    coverage_min_fail: float = 0.35
    tilt_spread_deg_min_warn: float = 10.0
    tilt_spread_deg_min_fail: float = 5.0
    distortion_sigma_corner_px_warn: float = 1.0
    distortion_sigma_corner_px_fail: float = 5.0
    projection_sigma_px_warn: float = 2.0
    projection_sigma_px_fail: float = 5.0
    working_distance_m: float = 1.0

    @classmethod
    def from_dict(cls, d: dict) -> "IntrinsicsThresholds":
        """Defaults overridden by ``d`` (finite numbers); unknown keys are refused (`CalibrationError`)."""
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise CalibrationError(f"unknown threshold(s) {sorted(unknown)}; known: {sorted(known)}")
        for k, v in d.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise CalibrationError(f"threshold {k} must be a finite number; got {v!r}")
        if "working_distance_m" in d and d["working_distance_m"] <= 0:
            raise CalibrationError(f"working_distance_m must be > 0; got {d['working_distance_m']}")
        return cls(**{k: float(v) for k, v in d.items()})

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class IntrinsicsVerdict:
    """The verdict of `intrinsics_verdict`.

    Attributes
    ----------
    verdict : str
        ``"PASS"``, ``"WARN"`` or ``"FAIL"``: the worst of the checks.
    reasons : list of str
        One per check that is not PASS, FAIL ones first.
    checks : list of dict
        Per criterion: ``{"check", "value", "unit", "warn", "fail", "kind" ("min"|"max"),
        "status", "detail"}`` (``value`` None when it could not be measured).
    thresholds : IntrinsicsThresholds
    projection : ProjectionUncertainty or None
        At ``thresholds.working_distance_m``.
    """

    verdict: str
    reasons: list
    checks: list
    thresholds: IntrinsicsThresholds
    projection: object = field(default=None, repr=False)

    @property
    def passed(self) -> bool:
        """Not FAIL (a WARN passes)."""
        return self.verdict != "FAIL"

    def to_dict(self) -> dict:
        return {"verdict": self.verdict, "reasons": list(self.reasons), "checks": list(self.checks),
                "thresholds": self.thresholds.to_dict(),
                "projection_uncertainty": self.projection.summary() if self.projection is not None else None}


def exit_code_of(verdict: str) -> int:
    """The exit code of a command that ends with ``verdict``: 0 PASS or WARN, 1 FAIL."""
    return 1 if verdict == "FAIL" else 0


def board_tilt_spread_deg(T_cam_board) -> tuple[float, float]:
    """(least-direction, RMS) tilt of the board normals against the optical axis, degrees.

    ``t`` is the (x, y) part of each board's unit normal in the camera frame (``T[:3, 2]``,
    turned to ``z > 0``); ``M = mean(t tᵀ)``. The least-direction tilt is
    ``asin(sqrt(λ_min(M)))`` — small when every view faces the camera or all are tilted
    about one axis — and the RMS tilt ``asin(sqrt(trace M))``.

    Parameters
    ----------
    T_cam_board : iterable of ndarray (4, 4)
    """
    N = np.array([np.asarray(T, dtype=np.float64)[:3, 2] for T in T_cam_board]).reshape(-1, 3)
    if N.size == 0:
        return 0.0, 0.0
    N = N * np.where(N[:, 2:3] < 0, -1.0, 1.0)
    t = N[:, :2]
    M = t.T @ t / len(t)
    lam = np.clip(np.linalg.eigvalsh(M), 0.0, 1.0)
    return (math.degrees(math.asin(math.sqrt(lam[0]))), math.degrees(math.asin(min(1.0, math.sqrt(lam.sum())))))


def _status(value, warn, fail, kind) -> str:
    if value is None:
        return "WARN"
    if kind == "max":
        return "FAIL" if value > fail else "WARN" if value > warn else "PASS"
    return "FAIL" if value < fail else "WARN" if value < warn else "PASS"


def intrinsics_verdict(result, thresholds: IntrinsicsThresholds | None = None, *, projection=None) -> IntrinsicsVerdict:
    """Judge an intrinsics calibration (module docstring).

    Parameters
    ----------
    result : IntrinsicsResult
    thresholds : IntrinsicsThresholds, optional
        Default: `IntrinsicsThresholds()`.
    projection : ProjectionUncertainty, optional
        Already computed at ``thresholds.working_distance_m`` (else computed here).

    Returns
    -------
    IntrinsicsVerdict
    """
    from ulscal.calib.uncertainty import distortion_corner_effect_px, projection_uncertainty

    th = thresholds or IntrinsicsThresholds()
    checks: list[dict] = []

    def add(name, value, unit, warn, fail, kind, detail, advice):
        st = _status(value, warn, fail, kind)
        checks.append({"check": name, "value": value, "unit": unit, "warn": float(warn), "fail": float(fail),
                       "kind": kind, "status": st, "detail": detail,
                       "reason": None if st == "PASS" else f"{st}: {detail}; {advice}"})

    def lim(kind, warn, fail, unit=""):
        op = "≥" if kind == "min" else "≤"
        return f"limits {op} {warn:g}{unit} (WARN) / {fail:g}{unit} (FAIL)"

    n = result.n_views_used
    add("views used", float(n), "", th.views_min_warn, th.views_min_fail, "min",
        f"{n} views used ({len(result.rejected)} outliers dropped); {lim('min', th.views_min_warn, th.views_min_fail)}",
        "take more views, tilted differently and spread over the image")
    add("reprojection RMS", float(result.rms_px), "px", th.rms_px_warn, th.rms_px_fail, "max",
        f"RMS {result.rms_px:.3f} px; {lim('max', th.rms_px_warn, th.rms_px_fail, ' px')}",
        "check focus, motion blur, the board's flatness and the distortion model")
    hold = result.holdout
    if hold is None:
        add("held-out / train RMS", None, "", th.holdout_ratio_warn, th.holdout_ratio_fail, "max",
            "no held-out figure (no split, or too few views to hold some out)",
            "give a hold-out (--holdout) with enough views that the calibration's predictions are checked")
    else:
        ratio = hold.holdout_rms_px / hold.train_rms_px if hold.train_rms_px > 0 else math.inf
        add("held-out / train RMS", float(ratio), "", th.holdout_ratio_warn, th.holdout_ratio_fail, "max",
            f"held-out RMS {hold.holdout_rms_px:.3f} px is {ratio:.2f} × the training RMS {hold.train_rms_px:.3f} px "
            f"({len(hold.held_out)} views held out); {lim('max', th.holdout_ratio_warn, th.holdout_ratio_fail)}",
            "the model does not predict new views: over-fitted distortion or inconsistent views")
    add("image coverage", float(result.coverage), "", th.coverage_min_warn, th.coverage_min_fail, "min",
        f"corners in {100 * result.coverage:.0f} % of the coverage grid's cells; "
        f"{lim('min', 100 * th.coverage_min_warn, 100 * th.coverage_min_fail, ' %')}",
        "add views with the board near the image corners and edges")
    least, rms = board_tilt_spread_deg(result.T_cam_board.values())
    add("board tilt spread", float(least), "deg", th.tilt_spread_deg_min_warn, th.tilt_spread_deg_min_fail, "min",
        f"the board normals spread {least:.1f}° in their least-tilted direction (RMS tilt {rms:.1f}°); "
        f"{lim('min', th.tilt_spread_deg_min_warn, th.tilt_spread_deg_min_fail, '°')}",
        "tilt the board by 20–40° about both its horizontal and its vertical axis")
    if any(not n.endswith("_px") for n in result.free):
        eff = distortion_corner_effect_px(result)
        bad = {k: e for k, e in eff.items() if e["sigma"] > abs(e["value"])}
        if not eff:
            add("undetermined distortion", None, "px", th.distortion_sigma_corner_px_warn,
                th.distortion_sigma_corner_px_fail, "max",
                "the image corners back-project outside the distortion model's domain: the distortion cannot be judged",
                "add views that reach the image corners")
        else:
            ranked = sorted(bad.items(), key=lambda kv: -kv[1]["sigma_corner_px"])
            value = ranked[0][1]["sigma_corner_px"] if ranked else 0.0
            terms = ", ".join(f"{k} = {e['value']:.3g} ± {e['sigma']:.2g} (±σ moves an image corner by "
                              f"{e['sigma_corner_px']:.2g} px)" for k, e in ranked) or "none"
            add("undetermined distortion", float(value), "px", th.distortion_sigma_corner_px_warn,
                th.distortion_sigma_corner_px_fail, "max",
                f"distortion terms with σ > |value|: {terms}; "
                f"{lim('max', th.distortion_sigma_corner_px_warn, th.distortion_sigma_corner_px_fail, ' px')}",
                "these terms are not determined by the views: add views near the image corners, or use a "
                "simpler distortion model (--model)")
    if projection is None:
        projection = projection_uncertainty(result, th.working_distance_m)
    mx = projection.max_sigma_px
    lat = projection.summary()["max_lateral_sigma_m"]
    add("projection uncertainty", mx, "px", th.projection_sigma_px_warn, th.projection_sigma_px_fail, "max",
        (f"largest projection σ over the image {mx:.2f} px (median {projection.median_sigma_px:.2f} px; "
         f"{1e3 * lat:.2g} mm laterally at {th.working_distance_m:g} m); "
         if mx is not None else "no grid point of the image back-projects inside the distortion model; ")
        + lim("max", th.projection_sigma_px_warn, th.projection_sigma_px_fail, " px"),
        "the intrinsics do not pin down where points project: more views, more tilt, more coverage")
    order = {v: k for k, v in enumerate(VERDICTS)}
    verdict = max((c["status"] for c in checks), key=order.__getitem__, default="PASS")
    reasons = [c["reason"] for c in sorted(checks, key=lambda c: -order[c["status"]]) if c["reason"]]
    return IntrinsicsVerdict(verdict, reasons, checks, th, projection)
