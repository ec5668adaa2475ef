"""The corner stage's artefacts: ``corners.json``, a PNG overlay on the acoustic image, an HTML page.

`corners_document` turns a `CornerRun` into the JSON document (schema ``ulscal.msis_corners/1``):

.. code-block:: text

    {"schema": "ulscal.msis_corners/1", "revolutions": N, "frame": "sonar" | "world", "static": bool,
     "preset": ..., "recording": ..., "mode": "continuous" | "sector",
     "corners": [{"revolution": k, "time": s, "x": m, "y": m, "covariance": [[m², m²], [m², m²]],
                  "angle_deg": ..., "orientation_deg": ..., "support": n, "score": ...,
                  "kind": "concave" | "convex", "landmark": l, "x_sonar": m, "y_sonar": m,
                  "covariance_sonar": [[m², m²], [m², m²]]}, ...],
     "scans": [{"revolution": k, "beams": [start, stop], "time": s, "returns": n, "points": n,
                "corners": n, "why": "...", "segmentation": {...}, "despike": {...}}, ...],
     "map": {"landmarks": [{"x", "y", "covariance", "angle_deg", "n_seen", "revolutions"}, ...]},
     "repeatability": {...}}

``x, y`` are in ``frame``: the sonar's (static vehicle, the same for every revolution) or the world
(with poses); ``covariance`` is theirs — with poses that carry a covariance, the uncertainty of the
sonar's pose at the corner's ``time`` included; ``x_sonar, y_sonar`` and ``covariance_sonar`` are
the measurement in the sonar frame at the corner's ``time`` (what an EKF-SLAM update takes, the
pose's uncertainty not included). ``revolution`` is the
scan's index among the recording's full turns (sector scans: sweeps), as ``--revolution`` counts
them; with ``--all``, among all its scans, partial ones included. Matplotlib is imported only by
`save_corners_png` (nothing below imports this module).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ulscal.msis.corners import CHI2_2DOF_95, CornerRun

__all__ = ["SCHEMA", "corners_document", "save_corners_png", "corners_html"]

SCHEMA = "ulscal.msis_corners/1"


def _f(x, nd=6):
    return None if x is None or not np.isfinite(x) else round(float(x), nd)


def corners_document(run: CornerRun, *, recording: str = "", extra: dict | None = None) -> dict:
    """The JSON document of a run (module doc)."""
    corners, scans = [], []
    for s_i, sc in enumerate(run.scans):
        cs = sc.corners
        xy, cov, orient = cs.in_world()
        lids = run.map.observation_landmark[s_i]
        for k in range(len(cs)):
            corners.append({
                "revolution": int(sc.index), "time": _f(cs.time_s[k], 6), "x": _f(xy[k, 0]), "y": _f(xy[k, 1]),
                "covariance": [[_f(cov[k, 0, 0], 9), _f(cov[k, 0, 1], 9)], [_f(cov[k, 1, 0], 9), _f(cov[k, 1, 1], 9)]],
                "angle_deg": _f(math.degrees(cs.angle_rad[k]), 3),
                "orientation_deg": _f(math.degrees(orient[k]), 3),
                "support": int(cs.support[k]), "score": _f(cs.score[k], 4),
                "kind": "convex" if cs.convex[k] else "concave", "landmark": int(lids[k]),
                "x_sonar": _f(cs.xy_sonar_m[k, 0]), "y_sonar": _f(cs.xy_sonar_m[k, 1]),
                "covariance_sonar": [[_f(cs.cov_sonar_m2[k, 0, 0], 9), _f(cs.cov_sonar_m2[k, 0, 1], 9)],
                                     [_f(cs.cov_sonar_m2[k, 1, 0], 9), _f(cs.cov_sonar_m2[k, 1, 1], 9)]],
            })
        scans.append({
            "revolution": int(sc.index), "beams": [int(sc.beams.start), int(sc.beams.stop)],
            "time": _f(sc.points.time_frame_s, 6), "returns": len(sc.returns), "points": len(sc.points),
            "corners": len(cs), "candidates": int(cs.n_candidates), "why": cs.why,
            "segmentation": {k: (_f(v, 4) if isinstance(v, float) else v)
                             for k, v in sc.returns.thresholds.summary().items()},
            "despike": sc.despiked.summary() if sc.despiked is not None else None,
        })
    m = run.map
    landmarks = [{"x": _f(m.xy_m[i, 0]), "y": _f(m.xy_m[i, 1]),
                  "covariance": [[_f(m.cov_m2[i, 0, 0], 9), _f(m.cov_m2[i, 0, 1], 9)],
                                 [_f(m.cov_m2[i, 1, 0], 9), _f(m.cov_m2[i, 1, 1], 9)]],
                  "angle_deg": _f(math.degrees(m.angle_rad[i]), 3), "n_seen": int(m.n_seen[i]),
                  "revolutions": [int(run.scans[s].index) for s in m.scans[i]]} for i in range(len(m))]
    later = sum(len(sc.corners) for sc in run.scans[1:])
    again = sum(int(np.sum([run.map.n_seen[l] > 1 and run.map.scans[l][0] < s for l in run.map.observation_landmark[s]]))
                for s in range(1, len(run.scans)))
    doc = {
        "schema": SCHEMA, "revolutions": len(run.scans), "frame": run.frame, "static": run.static,
        "preset": run.params.name, "recording": recording, "mode": run.mode,
        "corners": corners, "scans": scans, "map": {"landmarks": landmarks},
        "repeatability": {"corners_after_the_first_scan": later, "found_in_an_earlier_scan": again,
                          "fraction": (again / later) if later else None,
                          "landmarks_seen_more_than_once": int(np.sum(m.n_seen > 1)) if len(m) else 0},
    }
    if extra:
        doc.update(extra)
    return doc


def _ellipse(cov: np.ndarray, chi2: float = CHI2_2DOF_95, n: int = 48) -> np.ndarray:
    """Points (n, 2) of the ellipse ``Δᵀ Σ⁻¹ Δ = chi2`` around 0 (columns: x, y)."""
    w, v = np.linalg.eigh(0.5 * (cov + cov.T))
    t = np.linspace(0, 2 * math.pi, n)
    circle = np.stack([np.cos(t), np.sin(t)], -1)
    return (circle * np.sqrt(np.maximum(w, 0) * chi2)) @ v.T


def save_corners_png(path, beams, run: CornerRun, *, poses=None, x_vehicle_sonar=(0.0, 0.0, 0.0),
                     max_panels: int = 4, title: str = "") -> Path:
    """The acoustic image of each scan (up to ``max_panels``) with its segmented points, the walls
    fitted at each corner and the corners with their 95 % ellipses, in the scan's frame.

    Parameters
    ----------
    path : path-like
        PNG to write (atomically).
    beams : Beams
        The recording the run was made from.
    run : CornerRun
    poses, x_vehicle_sonar
        As given to `run_corners` (the images are motion-compensated alike).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ulscal.io.files import atomic_output
    from ulscal.msis.image import cartesian_image

    scans = run.scans[:max_panels]
    n = max(1, len(scans))
    fig, axes = plt.subplots(1, n, figsize=(6.2 * n, 6.4), squeeze=False)
    for ax, sc in zip(axes[0], scans):
        sb = beams.select(sc.beams)
        pts = sc.points
        reach = float(np.max(sb.n_bins * sb.bin_length_m))
        far = float(np.max(np.hypot(*pts.p_frame_m.T))) if len(pts) else reach
        r_img = min(reach, 1.15 * far + 1.0)
        res = max(float(np.median(sb.bin_length_m)), r_img / 400.0)
        img = cartesian_image(sb, resolution_m=res, max_range_m=r_img, poses=poses, x_vehicle_sonar=x_vehicle_sonar,
                              centre_time_s=pts.time_frame_s)
        finite = img.image_db[np.isfinite(img.image_db)]
        lo, hi = (np.percentile(finite, [2, 99.5]) if finite.size else (0.0, 1.0))
        ax.imshow(img.image_db, cmap="gray", vmin=lo, vmax=hi, extent=img.extent_m, interpolation="nearest")
        if sc.despiked is not None:
            dropped = ~sc.despiked.kept
            prim = sc.returns.primary()
            if dropped.any():
                from ulscal.geometry.polar import cartesian_from_polar
                from ulscal.geometry.se2 import oplus_point
                from ulscal.msis.image import beam_poses_in_frame

                x_ck, _, _ = beam_poses_in_frame(sb, poses, x_vehicle_sonar=x_vehicle_sonar,
                                                 centre_time_s=pts.time_frame_s)
                pd = oplus_point(x_ck[prim.beam[dropped]],
                                 cartesian_from_polar(prim.range_m[dropped], prim.bearing_rad[dropped]))
                ax.plot(pd[:, 1], pd[:, 0], "x", color="#ff5050", ms=4, mew=1, label="dropped (despiking)")
        ax.plot(pts.p_frame_m[:, 1], pts.p_frame_m[:, 0], ".", color="#37c8ff", ms=2.5, label="segmented points")
        cs = sc.corners
        for k in range(len(cs)):
            for w in cs.walls_m[k]:
                ax.plot(w[:, 1], w[:, 0], "-", color="#7dff6a", lw=1.6)
            e = _ellipse(cs.cov_m2[k]) + cs.xy_m[k]
            ax.plot(e[:, 1], e[:, 0], "-", color="#ffd400", lw=1.2)
            ax.plot(cs.xy_m[k, 1], cs.xy_m[k, 0], "*", color="#ffd400", ms=11, mec="k", mew=0.5)
            ax.annotate(f"{math.degrees(cs.angle_rad[k]):.0f}°", (cs.xy_m[k, 1], cs.xy_m[k, 0]), color="#ffd400",
                        xytext=(6, 6), textcoords="offset points", fontsize=8)
        ax.plot(0, 0, "+", color="w", ms=8)
        ax.set_xlim(-r_img, r_img)
        ax.set_ylim(-r_img, r_img)
        ax.set_aspect("equal")
        ax.set_xlabel("y, starboard (m)")
        ax.set_ylabel("x, forward (m)")
        ax.set_title(f"revolution {sc.index}: {len(cs)} corner{'s' if len(cs) != 1 else ''}, {len(pts)} points"
                     + ("" if run.static else " (motion-compensated)"), fontsize=9)
        if len(cs) == 0 and cs.why:
            ax.text(0.02, 0.02, "\n".join(_wrap(cs.why, 70)[:4]), transform=ax.transAxes, color="w", fontsize=7,
                    va="bottom", bbox=dict(facecolor="k", alpha=0.5, lw=0))
    axes[0][0].legend(loc="upper left", fontsize=7, framealpha=0.6)
    fig.suptitle((title + "\n" if title else "") + "walls fitted (green), corners with 95 % ellipses (yellow, true "
                 "size), in the frame of the sonar at each revolution's central time", fontsize=9)
    fig.tight_layout(rect=(0.0, 0.0, 1.0, 0.93))
    path = Path(path)
    with atomic_output(path) as fh:
        fig.savefig(fh, dpi=100, format="png")
    plt.close(fig)
    return path


def _wrap(text: str, width: int) -> list[str]:
    import textwrap

    return textwrap.wrap(text, width)


def corners_html(doc: dict, png: bytes | None = None, *, png_name: str = "corners.png") -> str:
    """A self-contained HTML page of the document (`ulscal.io.report_html`), with the PNG of
    `save_corners_png` (``png``, its bytes) embedded and named ``png_name`` in its caption."""
    from ulscal.io.report_html import DASH, Markup, figure, num, page, table

    def sig_cm(c, i):
        v = c["covariance"][i][i]
        return num(None if v is None else math.sqrt(max(v, 0.0)) * 100, decimals=1, why="no covariance")

    def val(v, decimals):                # corners_document turned a non-finite value into None
        return num(v, decimals=decimals, why="no finite value")

    corners = [(c["revolution"], val(c["time"], 2), val(c["x"], 3), val(c["y"], 3),
                f"{sig_cm(c, 0)} / {sig_cm(c, 1)}", val(c["angle_deg"], 1), val(c["orientation_deg"], 1), c["kind"],
                c["support"], val(c["score"], 2), c["landmark"]) for c in doc["corners"]]
    lms = [(i, val(lm["x"], 3), val(lm["y"], 3), val(lm["angle_deg"], 1), lm["n_seen"],
            ", ".join(map(str, lm["revolutions"]))) for i, lm in enumerate(doc["map"]["landmarks"])]
    scans = [(sc["revolution"], f"{sc['beams'][0]}–{sc['beams'][1] - 1}", sc["returns"], sc["points"], sc["corners"],
              sc["why"] or "", sc["segmentation"].get("why", "")) for sc in doc["scans"]]
    rep = doc.get("repeatability", {})
    frac = rep.get("fraction")
    n_rev = doc["revolutions"]
    intro = Markup("Preset <b>{}</b>; {} {} ({} scan); frame <b>{}</b>{}; {} corners, {} landmarks; repeatability: "
                   "{} of {} corners after the first revolution were found in an earlier one{}.").format(
        doc["preset"], n_rev, "revolution" if n_rev == 1 else "revolutions", doc["mode"], doc["frame"],
        " (static vehicle: no poses given)" if doc["static"] else "", len(doc["corners"]),
        len(doc["map"]["landmarks"]), rep.get("found_in_an_earlier_scan", 0),
        rep.get("corners_after_the_first_scan", 0), "" if frac is None else f" ({100 * frac:.0f} %)")
    fig = (figure(png, "Acoustic images with the segmented points, the walls fitted and the corners with their 95 % "
                       "ellipses.", file=png_name) if png is not None else Markup("<p>No image was made.</p>"))
    sections = [
        ("image", "Acoustic images", fig),
        ("corners", "Corners", table(("rev.", "time (s)", "x (m)", "y (m)", "σx / σy (cm)", "angle (°)",
                                      "orientation (°)", "kind", "support", "score", "landmark"),
                                     corners or [("no corners",) + (DASH,) * 10], align="rrrrrrrlrrr")),
        ("landmarks", "Landmarks (corners matched across revolutions)",
         table(("#", "x (m)", "y (m)", "angle (°)", "seen", "revolutions"), lms or [("none",) + (DASH,) * 5],
               align="rrrrrl")),
        ("revolutions", "Revolutions", table(("rev.", "beams", "returns", "points", "corners", "why none",
                                               "segmentation"), scans, align="rrrrrww")),
    ]
    recording = doc.get("recording") or ""
    return page(f"MSIS corners: {Path(recording).name}", sections, heading=f"Corners of {recording or 'a recording'}",
                intro=[intro], footer="Method and parameters: docs/msis_corners.md. Written by ulscal msis corners.")
