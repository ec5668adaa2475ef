"""The station report: one page, titled for the station run and complete on its own.

``report.html`` shows the verdict and every check against its limit (the intrinsics verdict with
its reasons), the 3-D point error where the stripe falls, the laser plane and the
head geometry as tables with units and σ, the camera pose in the head (``T_head_cam``), the
intrinsics section of `ulscal.calib.report` and its diagnostics (`ulscal.calib.diagnostics_report`:
per-view corners and residuals, board poses, residuals by region, leave-one-out); every figure
is embedded (the page mailed alone loses nothing). The numbers are in ``report.json`` (the intrinsics, as `write_intrinsics_report`
writes them, with their ``diagnostics``) and ``station.json`` (verdict, checks, laser plane, head);
the PNGs are written beside them (``intrinsics_*.png``, ``diagnostics_*.png``, ``laser_plane_residuals.png``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ulscal.calib.report import IntrinsicsSection, Report, Section
from ulscal.io.files import to_plain
from ulscal.io.report_html import Markup, kv_table, matrix_table, not_measured, num, png_bytes, table, vec

__all__ = ["write_station_report", "laser_plane_figure"]

#: How a check's value is shown: its unit → (the unit shown, factor).
_SHOWN = {"m": ("mm", 1e3)}


class _VerdictSection(Section):
    """The station's verdict, what it calibrated and each check against its limit."""

    key = "station"
    title = "Station verdict"
    in_json = False

    def __init__(self, cal, checks, passed, seconds):
        self.cal, self.checks, self.passed, self.seconds = cal, checks, passed, seconds

    def html(self, figure_html):
        d = self.cal.to_dict()
        dev = d.get("device", {})
        n_ok = sum(c["pass"] for c in self.checks)
        verdict = Markup('<b class="{}">{}</b> ({} of {} checks pass)').format(
            "ok" if self.passed else "bad", "PASS" if self.passed else "FAIL", n_ok, len(self.checks))
        head = kv_table([("verdict", verdict), ("serial number", dev.get("serial_number")),
                         ("device", dev.get("name") or not_measured("no device profile named")),
                         ("station run time", num(self.seconds, 3, unit="s"))])
        rows = []
        for c in self.checks:
            if "verdict" in c:                  # the intrinsics verdict: PASS / WARN pass, FAIL fails
                rows.append((c["check"], Markup('<span class="{}">{}</span>').format(
                    {"PASS": "ok", "WARN": "warn"}.get(c["verdict"], "bad"), c["verdict"]), "PASS or WARN",
                    Markup('<span class="{}">{}</span>').format("ok" if c["pass"] else "bad",
                                                                "pass" if c["pass"] else "FAIL")))
                continue
            unit, k = _SHOWN.get(c["unit"], (c["unit"], 1.0))
            rows.append((c["check"], num(c["value"] * k, 4, unit=unit),
                         ("≤ " if c["kind"] == "max" else "≥ ") + num(c["limit"] * k, 4, unit=unit),
                         Markup('<span class="{}">{}</span>').format("ok" if c["pass"] else "bad",
                                                                     "pass" if c["pass"] else "FAIL")))
        return head + table(("check", "value", "limit", "result"), rows, align="lrrl")


class _LaserPlaneSection(Section):
    """The laser plane fitted on the rig's plates over all rig stops, in the camera and head frames."""

    key = "laser_plane"
    title = "Laser plane"
    in_json = False

    def __init__(self, lp, T_head_cam):
        self.lp, self.T_head_cam = lp, np.asarray(T_head_cam, dtype=float)

    def figures(self):
        png = laser_plane_figure(self.lp)
        if png is None:
            return []
        return [("residuals", png, "Distance of every stripe point (on the rig plates) from the fitted laser plane, "
                                   "against its image row, per plate; RANSAC outliers are not shown.")]

    def html(self, figure_html):
        d = to_plain(self.lp.to_dict(self.T_head_cam), nonfinite="null")
        sigma_ang = d["normal_sigma_deg"]
        rows = [("unit normal n, camera frame", vec(d["normal_cam"], decimals=6, why="the fit failed"),
                 num(sigma_ang, 3, unit="° (angle)", why="not estimated")),
                ("offset d (n · p = d), camera frame", num(d["offset_cam_m"] * 1e3, decimals=3, unit="mm"),
                 num(None if d["offset_sigma_m"] is None else d["offset_sigma_m"] * 1e3, decimals=3, unit="mm",
                     why="not estimated")),
                ("unit normal n, head frame", vec(d.get("normal_head"), decimals=6, why="no T_head_cam"),
                 "σ as in the camera frame (T_head_cam's own σ not included)"),
                ("offset d, head frame", num(None if d.get("offset_head_m") is None else d["offset_head_m"] * 1e3,
                                             decimals=3, unit="mm", why="no T_head_cam"), ""),
                ("fit RMS (point to plane)", num(d["rms_m"] * 1e3, decimals=3, unit="mm"), ""),
                ("points in the fit", num(d["n_points"]), ""),
                ("RANSAC outliers left out", num(d["n_rejected"]), ""),
                ("rig stops", num(d["n_stops"]), "")]
        plates = table(("plate", "stripe points"), [(k, num(v)) for k, v in d["points_per_plate"].items()])
        return (table(("quantity", "value", "σ (1 std)"), rows, align="lrl")
                + Markup("<h3>Points per rig plate</h3>") + plates
                + Markup("<h3>Camera pose in the head, T_head_cam</h3>")
                + matrix_table(self.T_head_cam, decimals=6,
                               note="rotation (upper 3 × 3) and translation (last column, m)")
                + Markup("").join(figure_html.values()))


class _HeadSection(Section):
    """The head geometry from the head scan: rotation axis, zero offset, backlash, step, residuals."""

    key = "head"
    title = "Head geometry"
    in_json = False

    def __init__(self, head_res):
        self.h = to_plain(head_res.to_dict(), nonfinite="null")

    def html(self, figure_html):
        h = self.h
        mm = 1e3

        def scaled(xs, k):
            return None if xs is None else [None if x is None else x * k for x in xs]

        backlash = (num(h["backlash_deg"] * 60.0, 4, unit="arcmin") + " ("
                    + num(h["backlash_deg"], 4, unit="°") + ")")
        rows = [("rotation axis direction, body frame", vec(h["axis_body"], decimals=6),
                 num(h["axis_angle_sigma_deg"], 3, unit="° (angle)", why="not estimated")),
                ("point on the axis, body frame", vec(scaled(h["axis_point_body_m"], mm), decimals=3, unit="mm"),
                 vec(scaled(h["axis_point_body_sigma_m"], mm), decimals=3, unit="mm", why="not estimated")),
                ("zero offset", num(h["zero_offset_deg"], 5, unit="°"),
                 num(h["zero_offset_sigma_deg"], 3, unit="°", why="not estimated")),
                ("gear backlash", backlash,
                 "fixed (not estimated)" if h["backlash_fixed"] else
                 num(None if h["backlash_sigma_deg"] is None else h["backlash_sigma_deg"] * 60.0, 3, unit="arcmin",
                     why="not estimated")),
                ("motor step", num(h["step_deg"], 6, unit="°") + f" (nominal {num(h['step_deg_nominal'], 6)} °)", ""),
                ("step scale", num(h["step_scale"], 7),
                 num(h["step_scale_sigma"], 3) if h["step_scale_estimated"] else "fixed (not estimated)"),
                ("step-0 head pose, rotation vector σ", "",
                 vec(h["T_body_head_step0_rotvec_sigma_deg"], 3, unit="°")),
                ("step-0 head pose, translation σ", "",
                 vec(scaled(h["T_body_head_step0_t_sigma_m"], mm), decimals=3, unit="mm")),
                ("turn from the design head orientation", num(h["design_misalignment_deg"], 4, unit="°"), ""),
                ("head sector", vec(h["sector_deg"], 4, unit="°"), "")]
        fit = [("reprojection RMS", num(h["rms_px"], 4, unit="px")),
               ("σ0 (per coordinate)", num(h["sigma0_px"], 4, unit="px")),
               ("error model", h["error_model"]),
               ("view shift / trend / quadratic σ", " / ".join(num(h[k], 3) for k in (
                   "view_shift_sigma_px", "view_trend_sigma_px", "view_quadratic_sigma_px")) + " px"),
               ("RMS distance of the rays from the board corners", num(h["rms_m"] * mm, decimals=3, unit="mm")),
               ("views / corners / degrees of freedom", f"{h['n_views']} / {h['n_corners']} / {h['dof']}")]
        views = table(("view", "step", "direction", "corners", "RMS (px)", "max (px)", "RMS (mm)"),
                      [(v["name"], num(v["step"]), num(v["direction"]), num(v["n_corners"]), num(v["rms_px"], 3),
                        num(v["max_px"], 3), num(None if v["rms_m"] is None else v["rms_m"] * mm, decimals=3))
                       for v in h["per_view"]])
        rejected = (table(("view", "reason"), list(h["rejected"].items()), align="ll", cls="bad") if h["rejected"]
                    else Markup("<p>No head view was rejected.</p>"))
        return (table(("quantity", "value", "σ (1 std)"), rows, align="lrl")
                + Markup('<p class="small">Model: <code>{}</code>. {}</p>').format(h["model"],
                                                                                  h["zero_offset_definition"])
                + Markup("<h3>Fit</h3>") + kv_table(fit)
                + Markup("<h3>Head pose at step 0, T_body_head_step0</h3>")
                + matrix_table(h["T_body_head_step0"], decimals=6,
                               note="rotation (upper 3 × 3) and translation (last column, m)")
                + Markup("<h3>Views</h3>") + views + Markup("<h3>Rejected views</h3>") + rejected)


class _PointUncertaintySection(Section):
    """The scanner's 3-D point error where the stripe falls at 0.5, 1 and 2 m (`stripe_point_uncertainty`)."""

    key = "point_uncertainty"
    title = "3-D point uncertainty where the stripe falls"
    in_json = False

    def __init__(self, points, projection):
        self.points, self.projection = list(points), projection

    def figures(self):
        if self.projection is None:
            return []
        from ulscal.calib.report import projection_uncertainty_figure

        return [("stripe_on_projection_uncertainty", projection_uncertainty_figure(self.projection, None, self.points),
                 "The intrinsics' projection σ over the image (as in the intrinsics section) with the laser "
                 "stripe at 0.5, 1 and 2 m drawn over it: the part of the map that matters for the scanner.")]

    def html(self, figure_html):
        mm = 1e3
        rows = []
        for pt in self.points:
            s = pt.summary()
            if not s["n_points"]:
                rows.append((num(pt.distance_m, 3, unit="m"), "the stripe is outside the image", "", "", "", ""))
                continue
            rows.append((num(pt.distance_m, 3, unit="m"), f"{s['rows_px'][0]:.0f}–{s['rows_px'][1]:.0f}",
                         num(s["sigma_m"]["median"] * mm, 3, unit="mm") + " / " + num(s["sigma_m"]["max"] * mm, 3),
                         num(s["sigma_intrinsics_m"]["median"] * mm, 3, unit="mm"),
                         num(s["sigma_plane_m"]["median"] * mm, 3, unit="mm"),
                         num(s["sigma_depth_m"]["median"] * mm, 3, unit="mm")))
        return (table(("depth", "stripe rows (px)", "3-D σ median / max", "intrinsics part (median)",
                       "laser-plane part (median)", "depth σ (median)"), rows)
                + Markup('<p class="small">1-σ error of a triangulated stripe point (sqrt of the trace of its '
                         "covariance), in air in the camera frame, from the intrinsics' covariance (the pixel fixed, "
                         "the ray moves) and the laser plane's (the plane turning about its stripe points' centroid "
                         "and shifting along its normal), added as independent; the plane was fitted through the "
                         "same intrinsics, so near the rig's plates the sum is an upper estimate. The stripe "
                         "detector's own noise and the head's σ are not included.</p>")
                + Markup("").join(figure_html.values()))


def laser_plane_figure(lp) -> bytes | None:
    """Laser-plane residuals (mm) against image row, per plate, as PNG bytes; None without residuals."""
    if lp.residuals_m is None or len(lp.residuals_m) == 0:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4), constrained_layout=True)
    names = list(lp.points_per_plate)
    for k, name in enumerate(names):
        sel = lp.plate_index == k
        ax.plot(lp.rows_px[sel], lp.residuals_m[sel] * 1e3, ".", ms=3, label=f"{name} ({int(sel.sum())} points)")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("image row v, px")
    ax.set_ylabel("distance from the plane, mm")
    ax.set_title(f"laser plane: RMS {lp.rms_m * 1e3:.3f} mm, normal σ {np.degrees(lp.normal_sigma_rad):.4f}°, "
                 f"offset σ {lp.offset_sigma_m * 1e3:.3f} mm")
    ax.legend()
    return png_bytes(fig, dpi=110, bbox_inches=None)


def write_station_report(report_dir, intr, detection_rejected: dict, lp, head_res, checks: list, passed: bool,
                         res, images: dict | None = None) -> Path:
    """Write the station report into ``report_dir`` (created; module docstring); returns the folder.

    ``res`` is the run's `StationResult` (its calibration, run time and ``T_head_cam``);
    ``images`` maps the intrinsics' view names to their images (paths or arrays) for the
    diagnostics' per-image views.
    """
    from ulscal.calib.diagnostics_report import DiagnosticsSection

    report_dir = Path(report_dir)
    report_dir.mkdir(parents=True, exist_ok=True)
    rep = Report("ulscal intrinsics calibration")                # report.json: the intrinsics report's
    rep.add(_VerdictSection(res.calibration, checks, passed, res.seconds))
    rep.add(_LaserPlaneSection(lp, res.figures["T_head_cam"]))
    if head_res is not None:
        rep.add(_HeadSection(head_res))
    verdict = getattr(res, "intrinsics_verdict", None)
    if getattr(res, "point_uncertainty", None):
        rep.add(_PointUncertaintySection(res.point_uncertainty, verdict.projection if verdict is not None else None))
    rep.add(IntrinsicsSection(intr, detection_rejected, verdict))
    rep.add(DiagnosticsSection(intr, images=images))
    rep.write(report_dir, page_title=f"Station calibration — {res.calibration.serial_number}",
              intro=[Markup("The verdict, the checks, the laser plane and the head geometry are also in "
                            "<code>station.json</code>.")])
    station = {"verdict": "PASS" if passed else "FAIL", "checks": checks, "laser_plane": lp.to_dict(),
               "head": head_res.to_dict() if head_res is not None else None, "seconds": res.seconds,
               "intrinsics_verdict": verdict.verdict if verdict is not None else None,
               "intrinsics_reasons": list(verdict.reasons) if verdict is not None else [],
               "point_uncertainty": [pt.summary() for pt in getattr(res, "point_uncertainty", [])]}
    (report_dir / "station.json").write_text(json.dumps(to_plain(station), indent=1))
    return report_dir
