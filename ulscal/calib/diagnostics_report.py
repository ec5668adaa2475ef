"""The "Diagnostics" section of the intrinsics and station reports: it draws `ulscal.calib.diagnostics`.

`DiagnosticsSection` shows, for an `IntrinsicsResult`:

1. **per image**, the detected corners over the image with their residual vectors (magnified
   by the intrinsics section's arrow scale, `residual_arrow_scale`): a grid of JPEG thumbnails,
   each a link to the full-size image further down the page (no script: an ``<a href="#…">``
   to an embedded ``<figure id=…>``); without the image file (synthetic corners) the corners
   are drawn on a grey frame of the image's size;
2. **the board poses** in 3-D in the camera frame (each board's outline, numbered, and the
   camera's frustum), with a top view, and a per-view table (corners, RMS, distance, tilt);
3. **residuals by image region**: a heat map of the RMS residual per cell of the coverage grid
   (RMS and corner count written in each cell) and the cells with the largest RMS;
4. **leave-one-out**: per view, the largest shift of the projection at the image corners and the
   changes of fx, fy, cx, cy when the view is left out (bars), and the views ranked by that shift
   (table: Δ of fx, fy, cx, cy, k1 with Δ/σ, the left-out view's pose-only RMS).

Its numbers go into ``report.json`` as the section ``diagnostics``
(`IntrinsicsDiagnostics.summary` plus a per-view list); the three plots are written beside the
page as ``diagnostics_*.png``, the thumbnails and full-size views are only embedded.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ulscal.calib.report import Section, image_axes, nice_floor, residual_arrow_scale
from ulscal.io.files import to_plain
from ulscal.io.report_html import NBSP, Markup, figure, num, png_bytes, table, thumbnails

__all__ = ["DiagnosticsSection", "view_overlay_jpeg", "image_sources", "THUMB_WIDTH_PX"]

#: Width of a thumbnail, px (the page's CSS shows it at this width).
THUMB_WIDTH_PX = 220
_JPEG_QUALITY_FULL, _JPEG_QUALITY_THUMB = 80, 75
_CORNER_BGR, _ARROW_BGR = (40, 200, 40), (30, 30, 235)


def _grey_u8(img) -> np.ndarray:
    """A grey uint8 (H, W) of an image array (grey or colour, any depth)."""
    a = np.asarray(img)
    if a.ndim == 3:
        a = a[..., :3].mean(axis=2)
    if a.dtype == np.uint8:
        return a
    a = a.astype(np.float64)
    hi = float(np.nanmax(a)) if a.size else 0.0
    return np.clip(a * (255.0 / hi if hi > 0 else 1.0), 0, 255).astype(np.uint8)


def view_overlay_jpeg(image, image_size, q_px, e_px, arrow_scale: float, *, zoom: float = 1.0,
                      banner: str = "") -> bytes:
    """One view drawn for the report: the image (dimmed), its corners and their residual vectors, as JPEG.

    Parameters
    ----------
    image : ndarray (H, W) or (H, W, 3), or None
        The view's image; None (or an image of another size): a grey frame of ``image_size``.
    image_size : (width_px, height_px)
    q_px : ndarray, shape (N, 2)
        Observed corners, px.
    e_px : ndarray, shape (N, 2)
        Residuals ``observed − projected``, px; drawn from each corner, ``arrow_scale`` times longer.
    arrow_scale : float
        Arrow magnification.
    zoom : float
        Output size over the image size (< 1 for a thumbnail).
    banner : str
        A line of text written over the top of the image (ASCII).

    Returns
    -------
    bytes
        The JPEG file.
    """
    import cv2

    W, H = (int(s) for s in image_size)
    g = _grey_u8(image) if image is not None else None
    if g is None or g.shape != (H, W):
        g = np.full((H, W), 128, np.uint8)
    w, h = max(1, int(round(W * zoom))), max(1, int(round(H * zoom)))
    if (w, h) != (W, H):
        g = cv2.resize(g, (w, h), interpolation=cv2.INTER_AREA)
    bgr = cv2.cvtColor((g.astype(np.float32) * 0.7 + 40).astype(np.uint8), cv2.COLOR_GRAY2BGR)
    sx, sy = w / W, h / H
    shift = 4                                                     # sub-pixel drawing: 1/16 px
    one = 1 << shift

    def pt(u, v):
        return int(round((u + 0.5) * sx * one - 0.5 * one)), int(round((v + 0.5) * sy * one - 0.5 * one))

    r = int(round((1.2 if zoom < 0.6 else 2.5) * one))
    thick = 1 if zoom < 0.6 else 2
    q = np.asarray(q_px, dtype=np.float64).reshape(-1, 2)
    e = np.asarray(e_px, dtype=np.float64).reshape(-1, 2)
    for (u, v), (du, dv) in zip(q, e):
        cv2.circle(bgr, pt(u, v), r, _CORNER_BGR, 1, cv2.LINE_AA, shift)
    for (u, v), (du, dv) in zip(q, e):
        a, b = pt(u, v), pt(u + arrow_scale * du, v + arrow_scale * dv)
        length = math.hypot(b[0] - a[0], b[1] - a[1]) / one
        if length > 0.5:                                         # a head of about 3–4 px whatever the length
            cv2.arrowedLine(bgr, a, b, _ARROW_BGR, thick, cv2.LINE_AA, shift,
                            tipLength=min(0.45, (3.0 if zoom < 0.6 else 4.5) / length))
    if banner:
        scale = 0.45 if w < 900 else 0.6
        (tw, th), base = cv2.getTextSize(banner, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        cv2.rectangle(bgr, (0, 0), (min(w, tw + 10), th + base + 8), (0, 0, 0), -1)
        cv2.putText(bgr, banner, (5, th + 4), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    quality = _JPEG_QUALITY_THUMB if zoom < 0.6 else _JPEG_QUALITY_FULL
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("OpenCV could not encode a JPEG")
    return buf.tobytes()


def _load(src):
    """An image from a path or an array; None if it cannot be read (the view is drawn without it)."""
    if src is None:
        return None
    if isinstance(src, np.ndarray):
        return src
    from ulscal.calib.detect import load_image
    from ulscal.errors import UlscalError

    try:
        return load_image(src)
    except (UlscalError, OSError):
        return None


class DiagnosticsSection(Section):
    """The diagnostics of an intrinsics calibration (module docstring).

    Parameters
    ----------
    result : IntrinsicsResult
    diagnostics : IntrinsicsDiagnostics, optional
        Default: `intrinsics_diagnostics` of ``result`` (leave-one-out included).
    images : dict, optional
        View name → its image (a path, or an array (H, W) / (H, W, 3)); views without one are
        drawn on a grey frame.
    """

    key = "diagnostics"
    title = "Diagnostics"

    def __init__(self, result, diagnostics=None, images: dict | None = None):
        from ulscal.calib.diagnostics import intrinsics_diagnostics

        self.r = result
        self.d = diagnostics if diagnostics is not None else intrinsics_diagnostics(result)
        self.images = dict(images or {})
        #: Arrow magnification of the full-size views (the 99th-percentile residual 8 % of the
        #: image width long) and of the thumbnails (about as long on the screen as in the full-size view).
        self.arrow_scale = residual_arrow_scale(result, 0.08)
        self.thumb_arrow_scale = nice_floor(self.arrow_scale * result.image_size[0] / THUMB_WIDTH_PX)

    def _index(self) -> dict:
        return {n: k for k, n in enumerate(self.r.views)}

    def _view_rows(self) -> list[dict]:
        r = self.r
        out = []
        for n, p in zip(r.views, self.d.poses):
            e = np.asarray(r.residuals_px[n])
            src = self.images.get(n)
            out.append({"view": n, "n_corners": int(e.shape[0]), "rms_px": float(r.view_rms_px[n]),
                        "max_residual_px": float(np.hypot(e[:, 0], e[:, 1]).max()) if e.size else None,
                        "distance_m": p.distance_m, "tilt_deg": p.tilt_deg,
                        "image": None if src is None or isinstance(src, np.ndarray) else str(src)})
        return out

    # ------------------------------------------------------------------ numbers
    def to_json(self) -> dict:
        d = self.d.summary()
        d["views"] = self._view_rows()
        d["arrow_scale"] = self.arrow_scale
        d["n_thumbnails"] = len(self.r.views)
        return to_plain(d, nonfinite="null")

    # ------------------------------------------------------------------ plots
    def figures(self) -> list:
        import matplotlib

        matplotlib.use("Agg", force=False)
        out = [("board_poses", self._poses_figure(), self._poses_caption()),
               ("region_residuals", self._regions_figure(), self._regions_caption())]
        loo = self.d.leave_one_out
        if loo is not None and loo.views:
            out.append(("leave_one_out", self._loo_figure(), self._loo_caption()))
        return out

    def _poses_caption(self) -> str:
        return ("The boards of the used views in the camera frame (x right, y down, z along the optical axis; "
                "plotted with −y up) and the camera (grey pyramid, apex at the camera: its field of view, drawn short "
                "in 3-D and to the farthest board from above). Outline: "
                "the rectangle spanned by the detected corners; colour: the view's number, dark (1) to yellow "
                "(last). Left: 3-D; right: seen from above (x against z), numbered as in the table below. "
                "Distances scale with the target's stated square size.")

    def _poses_figure(self) -> bytes:
        import matplotlib.pyplot as plt
        from matplotlib import colormaps
        from matplotlib.ticker import MaxNLocator

        from ulscal.calib.diagnostics import camera_frustum

        poses = self.d.poses
        mm = 1e3
        far = max([float(np.max(p.points_cam_m[:, 2])) for p in poses] + [1e-3])
        fr = camera_frustum(self.r.camera, 1.1 * far) * mm                  # top view: to the farthest board
        near = min([float(np.min(p.points_cam_m[:, 2])) for p in poses] + [far])
        glyph = camera_frustum(self.r.camera, 0.35 * near) * mm             # 3-D: a small camera pyramid
        cmap = colormaps["viridis"]
        cols = [cmap(k / max(1, len(poses) - 1)) for k in range(len(poses))]
        fig = plt.figure(figsize=(12.5, 5.6))
        ax = fig.add_subplot(1, 2, 1, projection="3d")
        top = fig.add_subplot(1, 2, 2)

        def X(p):                    # camera frame (m) → plot axes (x, z, −y) in mm
            return p[..., 0] * mm, p[..., 2] * mm, -p[..., 1] * mm

        for k in (1, 2, 3, 4):
            ax.plot(*X(np.array([glyph[0], glyph[k]]) / mm), color="#777", lw=0.8)
            top.plot([fr[0, 0], fr[k, 0]], [fr[0, 2], fr[k, 2]], color="#999", lw=0.7)
        ax.plot(*X(glyph[[1, 2, 3, 4, 1]] / mm), color="#777", lw=0.8)
        for k, (p, c) in enumerate(zip(poses, cols)):
            if p.outline_cam_m is not None:
                o = p.outline_cam_m
                ax.plot(*X(o), color=c, lw=1.4)
                top.plot(o[:, 0] * mm, o[:, 2] * mm, color=c, lw=1.4)
            else:
                ax.scatter(*X(p.points_cam_m), color=c, s=2)
                top.plot(p.points_cam_m[:, 0] * mm, p.points_cam_m[:, 2] * mm, ".", color=c, ms=2)
            top.text(p.centre_cam_m[0] * mm, p.centre_cam_m[2] * mm, str(k + 1), fontsize=7, ha="center",
                     va="bottom")
        allp = np.vstack([glyph / mm] + [p.points_cam_m for p in poses])
        lo, hi = np.array(X(allp)).min(axis=1), np.array(X(allp)).max(axis=1)
        ax.set_box_aspect(tuple(np.maximum(hi - lo, 1e-9)))
        for a in (ax.xaxis, ax.yaxis, ax.zaxis):
            a.set_major_locator(MaxNLocator(4))
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("z (mm)")
        ax.set_zlabel("−y (mm)")
        ax.view_init(elev=18, azim=-72)
        ax.set_title("Board poses in the camera frame")
        top.set_aspect("equal")
        top.set_xlabel("x (mm)")
        top.set_ylabel("z (mm, optical axis)")
        top.set_title("Seen from above")
        top.grid(alpha=0.3)
        return png_bytes(fig, dpi=100)

    def _regions_caption(self) -> str:
        g = self.d.regions
        s = g.summary()
        return (f"RMS residual per cell of a {g.grid[0]}×{g.grid[1]} grid over the image (the coverage grid), "
                f"from the corners of the used views that fall in the cell; each cell reads its RMS (px) and its "
                f"corner count; blank cells hold no corner. Median cell RMS {num(s['median_cell_rms_px'], 3)} px, "
                f"largest {num(s['max_cell_rms_px'], 3)} px; overall RMS {num(self.r.rms_px, 3)} px.")

    def _regions_figure(self) -> bytes:
        import matplotlib.pyplot as plt

        g = self.d.regions
        W, H = g.image_size
        fig, ax = plt.subplots(figsize=(7.5, 7.5 * H / W + 0.6))
        rms = np.where(g.counts > 0, g.rms_px, np.nan)
        vmax = float(np.nanmax(rms)) if np.isfinite(rms).any() else 1.0
        im = ax.imshow(rms, extent=(-0.5, W - 0.5, H - 0.5, -0.5), cmap="inferno_r", vmin=0, vmax=vmax,
                       interpolation="nearest")
        gc, gr = g.grid
        fs = 7 if gc <= 12 else 5
        for j in range(gr):
            for i in range(gc):
                if g.counts[j, i] == 0:
                    continue
                uc = 0.5 * (g.u_edges_px[i] + g.u_edges_px[i + 1])
                vc = 0.5 * (g.v_edges_px[j] + g.v_edges_px[j + 1])
                dark = rms[j, i] > 0.6 * vmax
                ax.text(uc, vc, f"{rms[j, i]:.2f}\nn={g.counts[j, i]}", ha="center", va="center", fontsize=fs,
                        color="w" if dark else "k")
        for x in g.u_edges_px:
            ax.axvline(x, color="#999", lw=0.4)
        for y in g.v_edges_px:
            ax.axhline(y, color="#999", lw=0.4)
        image_axes(ax, g.image_size)
        fig.colorbar(im, ax=ax, label="RMS residual in the cell (px)", shrink=0.7)
        ax.set_title("Residuals by image region")
        return png_bytes(fig)

    def _loo_caption(self) -> str:
        loo = self.d.leave_one_out
        return (f"Leave-one-out: the calibration redone without each view ({len(loo.views)} recalibrations, "
                f"{loo.seconds:.1f} s). Top: the largest shift of the projection at the four image corners "
                "(each corner pixel back-projected with the full calibration, re-projected without the view); "
                "the three largest in red. Bottom: the change of fx, fy, cx and cy.")

    def _loo_figure(self) -> bytes:
        import matplotlib.pyplot as plt

        loo = self.d.leave_one_out
        names = [v.view for v in loo.views]
        x = np.arange(len(names))
        top3 = set(loo.ranking[:3])
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(max(7.0, 0.34 * len(names) + 2.5), 6.4), sharex=True)
        shift = [v.max_corner_shift_px for v in loo.views]
        a1.bar(x, np.nan_to_num(shift), color=["#c03030" if n in top3 else "#3070b0" for n in names])
        a1.set_ylabel("largest corner shift (px)")
        a1.set_title("What leaving each view out changes")
        w = 0.2
        for k, (p, c) in enumerate(zip(("fx_px", "fy_px", "cx_px", "cy_px"),
                                       ("#1f77b4", "#17becf", "#d62728", "#ff7f0e"))):
            a2.bar(x + (k - 1.5) * w, [loo.delta_of(n, p) for n in names], w, color=c, label=f"Δ{p[:2]}")
        a2.axhline(0, color="k", lw=0.6)
        a2.set_ylabel("change (px)")
        a2.legend(fontsize=7, ncol=4, loc="upper right")
        a2.set_xticks(x)
        a2.set_xticklabels(names, rotation=90, fontsize=7)
        return png_bytes(fig)

    # ------------------------------------------------------------------ html
    def _views_html(self) -> tuple[Markup, Markup]:
        r = self.r
        S = self.arrow_scale
        thumbs, full = [], []
        for k, n in enumerate(r.views):
            img = _load(self.images.get(n))
            q, e = r.image_points[n], r.residuals_px[n]
            rms = r.view_rms_px[n]
            ascii_name = n.encode("ascii", "replace").decode("ascii")
            thumbs.append((f"diag-view-{k + 1}",
                           view_overlay_jpeg(img, r.image_size, q, e, self.thumb_arrow_scale,
                                             zoom=THUMB_WIDTH_PX / r.image_size[0]),
                           f"{k + 1}. {n} — RMS {num(rms, 3)} px"))
            big = view_overlay_jpeg(img, r.image_size, q, e, S,
                                    banner=f"{k + 1}. {ascii_name}  RMS {rms:.3f} px  arrows x{S:g}")
            note = "" if img is not None else " No image file: the corners are drawn on a grey frame."
            cap = (Markup("{}. {}: {} corners (green), residuals observed − projected magnified {}× (red), RMS {} px, "
                          "largest {} px.{} ").format(k + 1, n, len(q), f"{S:g}", num(rms, 4),
                                                      num(float(np.hypot(e[:, 0], e[:, 1]).max()), 3), note)
                   + Markup('<a href="#diag-thumbs">Back to the thumbnails</a>'))
            full.append(figure(big, cap, alt=f"{n}: corners and residuals", mime="image/jpeg",
                               id=f"diag-view-{k + 1}"))
        return thumbnails(thumbs, id="diag-thumbs"), Markup("").join(full)

    def _poses_table(self) -> Markup:
        loo = self.d.leave_one_out
        rank = {n: k + 1 for k, n in enumerate(loo.ranking)} if loo is not None and loo.views else {}
        rows = []
        for k, v in enumerate(self._view_rows()):
            rows.append((str(k + 1), v["view"], num(v["n_corners"]), num(v["rms_px"], decimals=3),
                         num(v["max_residual_px"], decimals=3),
                         num(v["distance_m"] * 1e3, decimals=1), num(v["tilt_deg"], decimals=1),
                         num(rank.get(v["view"]), why="no leave-one-out")))
        return table(("#", "view", "corners", "RMS (px)", "largest |e| (px)", "distance (mm)", "tilt (°)",
                      "leave-one-out rank"), rows, align="rl")

    def _regions_table(self) -> Markup:
        rows = [(f"{c['u_px'][0]:.0f}–{c['u_px'][1]:.0f}", f"{c['v_px'][0]:.0f}–{c['v_px'][1]:.0f}",
                 num(c["n_corners"]), num(c["rms_px"], 3), num(c["mean_du_px"], 2), num(c["mean_dv_px"], 2))
                for c in self.d.regions.worst_cells(5)]
        return table(("u (px)", "v (px)", "corners", "RMS (px)", "mean du (px)", "mean dv (px)"), rows,
                     caption="The cells with the largest RMS")

    def _loo_html(self) -> Markup:
        loo = self.d.leave_one_out
        if loo is None:
            return Markup("<p>Leave-one-out not computed.</p>")
        if not loo.views:
            return Markup("<p>{}</p>").format(num(None, why=loo.why))
        names = list(loo.param_names)

        def cell(v, p):
            i = names.index(p)
            d, ds = v.delta[i], v.delta_sigma[i]
            if not math.isfinite(d):
                return num(None, why="recalibration failed")
            text = num(d, decimals=3) if p.endswith("_px") else num(d, decimals=5)
            if not math.isfinite(ds):
                return text
            return text + NBSP + ("(0.0σ)" if abs(ds) < 0.05 else f"({ds:+.1f}σ)")

        rows = []
        for k, n in enumerate(loo.ranking):
            v = loo.of(n)
            rows.append((str(k + 1), n, num(v.max_corner_shift_px, decimals=3, why=v.why or "recalibration failed"),
                         cell(v, "fx_px"), cell(v, "fy_px"), cell(v, "cx_px"), cell(v, "cy_px"),
                         cell(v, "k1"), num(v.left_out_rms_px, decimals=3, why="pose refit failed"),
                         num(self.r.view_rms_px[n], decimals=3)))
        intro = Markup("<p>{} In {:.1f} s ({} recalibrations). Ranked by the largest shift of the projection at "
                       "the four image corners; Δ is the value without the view minus the full calibration's, "
                       "(±nσ) in units of the full calibration's σ. The left-out view's RMS is after a pose-only "
                       "refit with the intrinsics that did not see it (a cross-validation figure).</p>").format(
            loo.method[0].upper() + loo.method[1:] + ".", loo.seconds, len(loo.views))
        return intro + table(("rank", "view left out", "largest corner shift (px)", "Δfx (px)", "Δfy (px)",
                              "Δcx (px)", "Δcy (px)", "Δk1", "left-out RMS (px)", "RMS in the full fit (px)"),
                             rows, align="rl")

    def html(self, figure_html: dict) -> Markup:
        thumbs, full = self._views_html()
        S = self.arrow_scale
        return (Markup("<p>Diagnostics computed in {:.1f} s: per image, where the boards were, where in the image "
                       "the residuals are and which views the result leans on.</p>").format(self.d.seconds)
                + Markup("<h3>Corners and residuals per image</h3>")
                + Markup("<p>Each used view with its detected corners (green) and residual vectors observed − "
                         "projected (red), magnified {}× in the thumbnails and {}× in the full-size images. Click a "
                         "thumbnail for the full-size image (further down this page).</p>").format(
                    f"{self.thumb_arrow_scale:g}", f"{S:g}")
                + thumbs
                + Markup("<h3>Board poses relative to the camera</h3>") + figure_html.get("board_poses", Markup(""))
                + self._poses_table()
                + Markup("<h3>Residuals by image region</h3>") + figure_html.get("region_residuals", Markup(""))
                + self._regions_table()
                + Markup("<h3>Views that most change the result (leave-one-out)</h3>")
                + figure_html.get("leave_one_out", Markup("")) + self._loo_html()
                + Markup("<h3>Full-size views</h3>") + full)


def image_sources(detections) -> dict:
    """View name → image path of `Detection`s that came from a file (for `DiagnosticsSection`)."""
    return {d.file: Path(d.path) for d in detections if getattr(d, "path", None)}
