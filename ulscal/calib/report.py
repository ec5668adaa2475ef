"""Calibration reports: one JSON file and one self-contained HTML page with the same numbers.

A `Report` is a list of sections. Each section gives its numbers (``to_json()``), its plots
(``figures()``: PNG images made with matplotlib's Agg backend) and its HTML (``html()``), so
later stages (laser plane, rig, head axis, verdict) add sections without touching this file's
layout: subclass `Section` and ``report.add(section)``.

``Report.write(out_dir)`` writes ``report.json``, ``report.html`` (PNG plots embedded as base64,
so the page can be mailed alone; laid out by `ulscal.io.report_html`, the builder every ulscal
report shares) and the PNG files beside them. A section with ``in_json = False`` shows on the
page only (the station's verdict, laser plane and head: their numbers are in ``station.json``).

`IntrinsicsSection` shows an `IntrinsicsResult`: its verdict (PASS / WARN / FAIL with the
reasons and every criterion against its limits, `ulscal.calib.verdict`), residual vectors over
the image (quiver, with the arrow scale stated), per-view RMS bars (rejected views marked),
corner coverage map, residual histogram, the projection-uncertainty heat map
(`ulscal.calib.uncertainty.projection_uncertainty` at the verdict's working distance),
parameters ± σ, the held-out RMS, the worst residuals and every rejected file with its reason.
`write_intrinsics_report` adds the "Diagnostics" section after it (`ulscal.calib.diagnostics_report`:
per-image corners and residuals, board poses, residuals by region, leave-one-out).
"""

from __future__ import annotations

import datetime
import json
import math
from pathlib import Path

import numpy as np

from ulscal.io.files import to_plain
from ulscal.io.report_html import Markup, figure, kv_table, num, page, png_bytes, table

__all__ = ["Section", "Report", "IntrinsicsSection", "write_intrinsics_report", "INTRINSICS_REPORT_FILES",
           "verdict_html", "projection_uncertainty_figure", "projection_uncertainty_caption", "residual_arrow_scale",
           "nice_floor", "image_axes"]

_VERDICT_CLASS = {"PASS": "ok", "WARN": "warn", "FAIL": "bad"}


def _plain(x):
    return to_plain(x, nonfinite="null")


def _meta_text(v) -> str:
    """A ``meta`` value as a reader sees it: lists joined, mappings as ``key: value``."""
    if isinstance(v, dict):
        return "; ".join(f"{k}: {_meta_text(x)}" for k, x in v.items())
    if isinstance(v, (list, tuple)):
        return ", ".join(_meta_text(x) for x in v)
    return num(v)


class Section:
    """One part of a report. Subclasses set ``key`` and ``title`` and override the three methods."""

    key = "section"
    title = "Section"
    #: Whether the section's numbers and figure files go into ``report.json``.
    in_json = True

    def to_json(self) -> dict:
        """The section's numbers (JSON-able)."""
        return {}

    def figures(self) -> list:
        """``[(name, png_bytes, caption), …]``."""
        return []

    def html(self, figure_html: dict) -> Markup:
        """The section's HTML body (`Markup`, made with `ulscal.io.report_html`);
        ``figure_html[name]`` is the ``<figure>`` of each figure, its PNG embedded."""
        return Markup("").join(figure_html.values())


class Report:
    """A titled list of sections, written as JSON + HTML (+ PNG files)."""

    def __init__(self, title: str, *, meta: dict | None = None):
        self.title = title
        self.meta = dict(meta or {})
        self.sections: list[Section] = []

    def add(self, section: Section) -> "Report":
        if any(s.key == section.key for s in self.sections):
            raise ValueError(f"a section with key {section.key!r} is already in the report")
        self.sections.append(section)
        return self

    def to_json(self) -> dict:
        return _plain({"schema": "ulscal.report/1", "title": self.title, "meta": self.meta,
                       "sections": {s.key: s.to_json() for s in self.sections if s.in_json}})

    def write(self, out_dir, *, page_title: str | None = None, intro=()) -> tuple[Path, Path]:
        """Write ``report.json``, ``report.html`` and the PNGs into ``out_dir`` (created).

        ``page_title`` titles the HTML page (default: the report's ``title``, which
        ``report.json`` keeps); ``intro`` adds paragraphs under it. Returns (html_path, json_path).
        """
        import matplotlib

        matplotlib.use("Agg", force=False)
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        created = datetime.datetime.now(datetime.timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")
        doc = self.to_json()
        doc["created_utc"] = created
        sections = []
        for s in self.sections:
            figs = {}
            files = []
            for name, png, caption in s.figures():
                fname = f"{s.key}_{name}.png"
                (out / fname).write_bytes(png)
                files.append(fname)
                figs[name] = figure(png, caption, file=fname)
            if s.in_json:
                doc["sections"][s.key]["figure_files"] = files
            sections.append((s.key, s.title, s.html(figs)))
        meta_rows = [(k, _meta_text(v)) for k, v in self.meta.items()]
        title = page_title or self.title
        html = page(title, sections,
                    intro=[Markup("Created {}. The same numbers are in <code>report.json</code>.").format(created),
                           *intro],
                    header_table=kv_table(meta_rows) if meta_rows else "")
        html_path = out / "report.html"
        json_path = out / "report.json"
        html_path.write_text(html, encoding="utf-8")
        json_path.write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n", encoding="utf-8")
        return html_path, json_path


def _all_residuals(result) -> tuple[np.ndarray, np.ndarray]:
    """The observed corners (N, 2) and their residuals (N, 2) of every used view, px."""
    q = np.concatenate([result.image_points[n] for n in result.views])
    e = np.concatenate([result.residuals_px[n] for n in result.views])
    return q, e


def residual_arrow_scale(result, fraction: float = 0.04) -> float:
    """Arrow magnification of the residual plots: the 99th-percentile residual is drawn ``fraction``
    of the image width long (4 %), rounded down to 1, 2 or 5 × 10^k."""
    _, e = _all_residuals(result)
    m = float(np.percentile(np.hypot(e[:, 0], e[:, 1]), 99)) if e.size else 0.0
    if m <= 0:
        return 1.0
    return nice_floor(fraction * result.image_size[0] / m)


def nice_floor(s: float) -> float:
    """``s`` (> 0) rounded down to 1, 2 or 5 × 10^k."""
    k = math.floor(math.log10(s))
    for mult in (5, 2, 1):
        if mult * 10 ** k <= s:
            return float(mult * 10 ** k)
    return float(10 ** k)


class IntrinsicsSection(Section):
    """The intrinsics calibration: figures, parameters ± σ, held-out RMS, rejected files.

    Parameters
    ----------
    result : IntrinsicsResult
    detection_rejected : dict, optional
        File → reason for images that gave no corners (they appear in the per-view chart and
        the rejected table).
    verdict : IntrinsicsVerdict, optional
        Default: `intrinsics_verdict` of ``result`` with the default thresholds.
    """

    key = "intrinsics"
    title = "Camera intrinsics"

    def __init__(self, result, detection_rejected: dict | None = None, verdict=None):
        from ulscal.calib.verdict import intrinsics_verdict

        self.r = result
        self.det_rejected = dict(detection_rejected or {})
        self.verdict = verdict if verdict is not None else intrinsics_verdict(result)

    # ------------------------------------------------------------------ numbers
    def to_json(self) -> dict:
        d = self.r.summary()
        d["rejected_detection"] = dict(self.det_rejected)
        d["rejected_outliers"] = dict(self.r.rejected)
        d["rejected"] = {**self.det_rejected, **self.r.rejected}
        d["coverage_grid_counts"] = self.r.coverage_grid.tolist() if self.r.coverage_grid is not None else None
        d["rounds"] = _plain(self.r.rounds)
        d["quiver_scale"] = self._quiver_scale()
        v = self.verdict
        d["verdict"] = v.verdict
        d["reasons"] = list(v.reasons)
        d["verdict_checks"] = list(v.checks)
        d["verdict_thresholds"] = v.thresholds.to_dict()
        pu = v.projection
        d["projection_uncertainty"] = dict(pu.summary(), sigma_px_grid=np.where(pu.valid, pu.sigma_px, np.nan).tolist())
        return _plain(d)

    def _all_residuals(self):
        return _all_residuals(self.r)

    def _quiver_scale(self) -> float:
        return residual_arrow_scale(self.r)

    # ------------------------------------------------------------------ plots
    def figures(self) -> list:
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt

        r = self.r
        W, H = r.image_size
        out = []
        q, e = self._all_residuals()
        mag = np.hypot(e[:, 0], e[:, 1])

        # 1. residual vectors
        S = self._quiver_scale()
        fig, ax = plt.subplots(figsize=(7.5, 7.5 * H / W + 0.6))
        ax.quiver(q[:, 0], q[:, 1], e[:, 0] * S, e[:, 1] * S, mag, angles="xy", scale_units="xy", scale=1.0,
                  cmap="viridis", width=0.0025)
        ref = float(np.percentile(mag, 90)) if mag.size else 0.1
        ref = float(f"{ref:.1g}") if ref > 0 else 0.1
        ax.annotate("", xy=(0.05 * W + ref * S, 0.96 * H), xytext=(0.05 * W, 0.96 * H),
                    arrowprops=dict(arrowstyle="->", color="r"))
        ax.text(0.05 * W, 0.94 * H, f"{ref:g} px", color="r")
        ax.set_xlim(-0.5, W - 0.5)
        ax.set_ylim(H - 0.5, -0.5)
        ax.set_aspect("equal")
        ax.set_xlabel("u (px)")
        ax.set_ylabel("v (px)")
        ax.set_title(f"Residuals observed − projected, arrows magnified ×{S:g}")
        out.append(("residual_vectors", png_bytes(fig),
                    f"Reprojection residuals of all {len(mag)} corners of the {r.n_views_used} used views, drawn "
                    f"at the corners and magnified {S:g}× (an arrow of {S:g} px on the image axes is a 1 px "
                    f"residual; red reference arrow: {ref:g} px). Colour: residual length."))

        # 2. per-view RMS
        names = list(r.views) + list(r.rejected) + list(self.det_rejected)
        vals = ([r.view_rms_px[n] for n in r.views] + [r.rejected_view_rms_px.get(n, 0.0) for n in r.rejected]
                + [0.0] * len(self.det_rejected))
        held = set(r.holdout.held_out) if r.holdout else set()
        colours = (["#f0a030" if n in held else "#3070b0" for n in r.views] + ["#c03030"] * len(r.rejected)
                   + ["#888888"] * len(self.det_rejected))
        fig, ax = plt.subplots(figsize=(max(6.0, 0.28 * len(names) + 2), 4))
        x = np.arange(len(names))
        ax.bar(x, vals, color=colours)
        for k, n in enumerate(names):
            if n in self.det_rejected:
                ax.text(k, 0, "×", ha="center", va="bottom", color="#c03030", fontsize=12)
        ax.axhline(r.rms_px, color="k", lw=0.8, ls=":", label=f"overall RMS {r.rms_px:.3f} px")
        if r.rounds and "threshold_px" in r.rounds[-1]:
            ax.axhline(r.rounds[-1]["threshold_px"], color="#c03030", lw=0.8, ls="--",
                       label=f"outlier threshold {r.rounds[-1]['threshold_px']:.3f} px")
        ax.set_xticks(x)
        ax.set_xticklabels(names, rotation=90, fontsize=7)
        ax.set_ylabel("view RMS (px)")
        from matplotlib.patches import Patch

        handles = ax.get_legend_handles_labels()[0] + [
            Patch(color="#3070b0", label="used"), Patch(color="#f0a030", label="used, held out in the split"),
            Patch(color="#c03030", label="rejected outlier"), Patch(color="#888888", label="× no corners")]
        ax.legend(handles=handles, fontsize=7, loc="upper right")
        ax.set_title("RMS reprojection error per view")
        out.append(("view_rms", png_bytes(fig),
                    "True RMS (sqrt of the mean squared residual) per view. Red: views rejected as outliers (their "
                    "RMS in the round that dropped them); grey ×: images without corners."))

        # 3. coverage
        grid = r.coverage_grid
        fig, ax = plt.subplots(figsize=(7.5, 7.5 * H / W + 0.6))
        im = ax.imshow(grid, extent=(-0.5, W - 0.5, H - 0.5, -0.5), cmap="Greens", vmin=0, alpha=0.8,
                       interpolation="nearest")
        ax.plot(q[:, 0], q[:, 1], ".", ms=1.5, color="k")
        gr, gc = grid.shape
        for i in range(gc + 1):
            ax.axvline(-0.5 + i * W / gc, color="#999", lw=0.5)
        for j in range(gr + 1):
            ax.axhline(-0.5 + j * H / gr, color="#999", lw=0.5)
        ax.set_xlim(-0.5, W - 0.5)
        ax.set_ylim(H - 0.5, -0.5)
        ax.set_aspect("equal")
        fig.colorbar(im, ax=ax, label="corners per cell", shrink=0.7)
        ax.set_title(f"Corner coverage: {100 * r.coverage:.0f} % of {gc}×{gr} cells")
        out.append(("coverage", png_bytes(fig),
                    f"Corners of the used views over the image; cells of a {gc}×{gr} grid shaded by their corner "
                    f"count. {100 * r.coverage:.0f} % of the cells hold at least one corner: distortion is "
                    "extrapolated, not measured, in the empty ones."))

        # 4. histogram
        fig, ax = plt.subplots(figsize=(6, 3.8))
        bins = np.linspace(0, max(float(mag.max()) if mag.size else 1.0, 1e-6), 40)
        ax.hist(mag, bins=bins, color="#3070b0")
        ax.axvline(r.rms_px, color="k", ls=":", label=f"RMS {r.rms_px:.3f} px")
        ax.set_xlabel("|residual| (px)")
        ax.set_ylabel("corners")
        ax.legend()
        ax.set_title("Residual lengths")
        out.append(("residual_histogram", png_bytes(fig),
                    f"Lengths of the {len(mag)} residuals; the RMS is sqrt(mean |e|²) = {r.rms_px:.4f} px."))

        # 5. projection uncertainty
        out.append(("projection_uncertainty", projection_uncertainty_figure(self.verdict.projection, q),
                    projection_uncertainty_caption(self.verdict.projection)))
        return out

    # ------------------------------------------------------------------ html
    def html(self, figure_html: dict) -> Markup:
        r = self.r
        rows = []
        for n, v, s in zip(r.param_names, r.params, r.sigma):
            free = n in r.free
            rel = num(100 * s / abs(v), 3, unit="%", why="σ not estimated") if free and v != 0 else "—"
            unit = "px" if n.endswith("_px") else "1"
            rows.append((n, num(v, 8), num(s, 3, why="not estimated") if free else "fixed", unit, rel))
        params = table(("parameter", "value", "σ (1 std)", "unit", "σ / |value|"), rows)
        hold = r.holdout
        no_split = "no held-out split"
        figs = [("true RMS over all corners", num(r.rms_px, 5, unit="px")),
                ("OpenCV's returned RMS", num(r.rms_opencv_px, 5, unit="px")),
                ("held-out RMS, pose-only refit", num(hold.holdout_rms_px, 5, unit="px") if hold else no_split),
                ("training RMS of the split", num(hold.train_rms_px, 5, unit="px") if hold else no_split),
                ("per-coordinate residual σ", num(r.residual_sigma_px, 5, unit="px")),
                ("views used / outliers / without corners",
                 f"{r.n_views_used} / {len(r.rejected)} / {len(self.det_rejected)}"),
                ("corners used", str(r.n_corners)),
                ("image coverage", num(100 * r.coverage, decimals=1, unit="%")),
                ("distortion model", r.model),
                ("image size", f"{r.image_size[0]} × {r.image_size[1]} px")]
        figures_tbl = table(("figure", "value"), figs)
        split = Markup("")
        if hold:
            split = (Markup("<p>Held-out split: trained on {} views, held out {}; each held-out view gets a pose-only "
                            "refit (cv2.solvePnP, SOLVEPNP_ITERATIVE) with the training intrinsics fixed.</p>")
                     .format(len(hold.train), ", ".join(hold.held_out))
                     + table(("held-out view", "RMS (px)"), [(n, num(v, 4)) for n, v in hold.view_rms_px.items()]))
        worst = table(("view", "corner", "|e| (px)", "u (px)", "v (px)", "du (px)", "dv (px)"),
                      [(w["view"], str(w["corner"]), num(w["residual_px"], 4), num(w["u_px"], 6),
                        num(w["v_px"], 6), num(w["du_px"], 3), num(w["dv_px"], 3)) for w in r.worst])
        rej_rows = ([(n, "no corners", why) for n, why in self.det_rejected.items()]
                    + [(n, "outlier", why) for n, why in r.rejected.items()])
        rejected = (table(("file", "stage", "reason"), rej_rows, align="lll", cls="bad") if rej_rows
                    else Markup("<p>No image was rejected.</p>"))
        rule = (Markup("<p>Outlier rule: {}.</p>").format(r.outlier_rule.describe()) if r.outlier_rule
                else Markup("<p>No outlier rejection.</p>"))
        notes = Markup("").join(Markup('<p class="note">{}</p>').format(n) for n in r.notes)
        return (verdict_html(self.verdict) + Markup("<h3>Figures</h3>") + figures_tbl + Markup("<h3>Parameters</h3>") + params
                + Markup("<p>σ from the Jacobian of the reprojection (poses eliminated), scaled by the residual "
                         "variance; OpenCV's stdDeviationsIntrinsics are in report.json (sigma_opencv). Unit 1: "
                         "a dimensionless distortion coefficient.</p>")
                + split + Markup("<h3>Plots</h3>") + Markup("").join(figure_html.values())
                + Markup("<h3>Largest residuals</h3>") + worst + Markup("<h3>Rejected images</h3>") + rule + rejected
                + notes)


def verdict_html(v) -> Markup:
    """The verdict of an `IntrinsicsVerdict`: the word, its reasons and every criterion against its limits."""
    cls = _VERDICT_CLASS[v.verdict]
    head = Markup('<h3>Verdict: <span class="{}">{}</span></h3>').format(cls, v.verdict)
    reasons = (Markup("<ul>") + Markup("").join(Markup("<li>{}</li>").format(x) for x in v.reasons)
               + Markup("</ul>")) if v.reasons else Markup("<p>Every criterion passes.</p>")
    rows = []
    for c in v.checks:
        op = "≥" if c["kind"] == "min" else "≤"
        unit = c["unit"] if c["unit"] != "deg" else "°"
        rows.append((c["check"], num(c["value"], 4, unit=unit, why="see the reason"),
                     f"{op} {num(c['warn'], 4)} / {num(c['fail'], 4)}",
                     Markup('<span class="{}">{}</span>').format(_VERDICT_CLASS[c["status"]], c["status"]),
                     c["detail"]))
    return (head + reasons + table(("criterion", "value", "limits WARN / FAIL", "result", "detail"), rows,
                                   align="lrrlw")
            + Markup('<p class="small">Limits: <code>ulscal calibrate intrinsics --thresholds FILE</code> '
                     "(docs/calibration.md).</p>"))


def image_axes(ax, image_size) -> None:
    """Matplotlib axes over an image of ``(width_px, height_px)``: pixel centres at integers, v
    downwards, equal scales, labelled u and v (px)."""
    W, H = image_size
    ax.set_xlim(-0.5, W - 0.5)
    ax.set_ylim(H - 0.5, -0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")


def projection_uncertainty_caption(pu) -> str:
    """The caption of `projection_uncertainty_figure`."""
    s = pu.summary()
    return (f"Projection uncertainty: σ (worst direction) of the pixel of a point fixed in the camera frame at "
            f"{pu.distance_m:g} m, from the intrinsics' covariance (first order), over a {pu.grid[0]}×{pu.grid[1]} "
            f"grid of the image: median {num(s['median_sigma_px'], 3)} px, largest {num(s['max_sigma_px'], 3)} px "
            f"(laterally {num(None if s['max_lateral_sigma_m'] is None else 1e3 * s['max_lateral_sigma_m'], 3)} mm "
            "at that distance). Dots: the corners used; where there are none the distortion is extrapolated.")


def projection_uncertainty_figure(pu, q_px=None, stripes=()) -> bytes:
    """Heat map of `ProjectionUncertainty.sigma_px` over the image (PNG bytes), corners ``q_px`` (N, 2)
    dotted, and the laser stripes ``stripes`` (`StripePointUncertainty`: ``q_px``, ``distance_m``) drawn."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    W, H = pu.image_size
    sig = np.where(pu.valid, pu.sigma_px, np.nan)
    fig, ax = plt.subplots(figsize=(7.5, 7.5 * H / W + 0.6))
    im = ax.imshow(sig, extent=(-0.5, W - 0.5, H - 0.5, -0.5), cmap="magma_r", vmin=0, interpolation="bilinear")
    if np.isfinite(sig).sum() >= 4 and np.nanmax(sig) > np.nanmin(sig):
        cs = ax.contour(pu.q_px[..., 0], pu.q_px[..., 1], sig, levels=6, colors="w", linewidths=0.7)
        ax.clabel(cs, fmt="%.2g", fontsize=7)
    if q_px is not None and len(q_px):
        ax.plot(q_px[:, 0], q_px[:, 1], ".", ms=1.0, color="#3af")
    for pt, colour in zip(stripes, ("#0af", "#0c6", "#fd0", "#f5f")):
        if pt.q_px.size:
            ax.plot(pt.q_px[:, 0], pt.q_px[:, 1], "-", lw=2, color=colour, label=f"stripe at {pt.distance_m:g} m")
    if any(pt.q_px.size for pt in stripes):
        ax.legend(fontsize=8, loc="lower right")
    image_axes(ax, pu.image_size)
    fig.colorbar(im, ax=ax, label="σ of the projection (px)", shrink=0.7)
    ax.set_title(f"Projection uncertainty at {pu.distance_m:g} m" + (" and the laser stripe" if stripes else ""))
    return png_bytes(fig)


#: The files `write_intrinsics_report` writes into its folder (fnmatch patterns: the PNGs are
#: ``<section key>_<figure>.png``), for `ulscal.io.files.refuse_overwriting_inputs`.
INTRINSICS_REPORT_FILES = ("report.html", "report.json", f"{IntrinsicsSection.key}_*.png", "diagnostics_*.png")


def write_intrinsics_report(out_dir, result, *, detection_rejected: dict | None = None, title: str | None = None,
                            meta: dict | None = None, verdict=None, images: dict | None = None,
                            diagnostics=True) -> tuple[Path, Path]:
    """Write the intrinsics report (``report.html``, ``report.json``, PNGs) into ``out_dir``.

    ``verdict`` (an `IntrinsicsVerdict`) defaults to the default thresholds' one. The
    "Diagnostics" section (`ulscal.calib.diagnostics_report.DiagnosticsSection`) follows the
    intrinsics: ``diagnostics`` is True (computed here, leave-one-out included), an
    `IntrinsicsDiagnostics` already computed, or False (no section); ``images`` maps view names
    to their image files (or arrays) for its per-image views. Returns (html_path, json_path).
    """
    rep = Report(title or "ulscal intrinsics calibration", meta=meta)
    rep.add(IntrinsicsSection(result, detection_rejected, verdict))
    if diagnostics is not False:
        from ulscal.calib.diagnostics_report import DiagnosticsSection

        rep.add(DiagnosticsSection(result, None if diagnostics is True else diagnostics, images))
    return rep.write(out_dir)
