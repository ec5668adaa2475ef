r"""The jig report: registration, features, deviations → ``report.json``, ``report.html``, PNGs.

`run_report` is the whole stage (``ulscal report`` is a thin wrapper)::

    scan (cloud + sidecar) ──register──> T_jig_body ──features──> values ± U, pass/fail
                                   └──────────deviation──────────> error vs range / incidence

Outputs in ``out_dir``:

- ``report.json`` (schema ``ulscal.jigreport/1``): ``verdict`` (``PASS`` when every toleranced
  feature passes), ``header`` (report time and software version; cloud file, SHA-256, point
  count; device serial, calibration checksum, water, cloud software version and time from
  the sidecar, ``"unknown"`` where absent; jig model), ``features`` (one entry each:
  ``nominal_mm``, ``measured_mm``, ``deviation_mm`` = measured − nominal, ``tolerance_mm``,
  ``uncertainty_mm`` (expanded, k = 2), ``pass``, ``decision_iso14253_1``, ``n_points``,
  ``fit_rms_mm``, ``details``; angles in ``_deg``), ``registration``, ``deviation`` (summary,
  by range, by incidence, by object), ``figures`` and ``notes``;
- ``report.html``: the same numbers, self-contained (the PNGs embedded as base64; laid out by
  `ulscal.io.report_html`): a quantity without a value reads "not measured" and why, never ``nan``;
- ``deviation_map.png``, ``error_vs_range.png``, ``error_vs_incidence.png``,
  ``deviation_histogram.png``, ``features.png``.
"""

from __future__ import annotations

import datetime
import json
from pathlib import Path

import numpy as np

from ulscal import __version__
from ulscal.io.report_html import (DASH, NBSP, Markup, figure, kv_table, matrix_table, not_measured, num, page,
                                   png_bytes, table, vec)

__all__ = ["run_report", "build_report", "write_report", "REPORT_SCHEMA", "summary_table"]

REPORT_SCHEMA = "ulscal.jigreport/1"


def _now_utc() -> str:
    return datetime.datetime.now(datetime.timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")


def build_report(scan, jig, *, coarse: str = "auto", seed: int = 0, T_init=None, progress=None):
    """Register, measure and compare a checked scan (`ulscal.metrology.scan.Scan`).

    Returns
    -------
    doc : dict
        The JSON document (module docstring).
    arrays : dict
        What the figures need: ``p_body`` (N, 3), ``dev`` (`DeviationResult`), ``features``.

    Raises
    ------
    RegistrationError
        If the scan cannot be registered with confidence.
    """
    from ulscal.geometry.transforms import apply_points
    from ulscal.metrology.deviation import signed_deviation
    from ulscal.metrology.features import MeasurementContext, measure_features
    from ulscal.metrology.registration import register

    say = progress or (lambda msg: None)
    say(f"registering {scan.xyz.shape[0]} points to {jig.name}")
    reg = register(scan.xyz, jig, T_init=T_init, coarse=coarse, sigma_m=scan.attr("sigma_m"), seed=seed,
                   progress=lambda msg: say(f"  {msg}"))
    p_jig = apply_points(reg.T_jig_body, scan.xyz)
    origin = reg.T_jig_body[:3, 3]
    say("measuring the features")
    ctx = MeasurementContext(p_jig, scan.attr("sigma_m"), scan.attr("frame"), origin, jig,
                             rot_sigma_rad=float(np.radians(reg.sigma_rotation_deg)),
                             axis_jig=reg.T_jig_body[:3, 2], row_px=scan.attr("row_px"))
    feats = measure_features(ctx, progress=lambda k, n, name: say(f"  feature {k}/{n}: {name}"))
    say("signed deviation from the model")
    dev = signed_deviation(p_jig, jig, origin_jig=origin, range_m=scan.attr("range_m"),
                           incidence_rad=scan.attr("incidence_rad"), sigma_m=scan.attr("sigma_m"))
    tol = [f for f in feats if f.toleranced]
    failed = [f.name for f in tol if not f.passed]
    notes = list(scan.notes) + list(reg.notes)
    if "frame" not in scan.attributes:
        notes.append("the cloud has no 'frame' (profile) attribute: edges are located from the observed samples only "
                     "and ray directions run from the scanner origin (less accurate boss centres)")
    if "frame" in scan.attributes and "row_px" not in scan.attributes:
        notes.append("the cloud has no 'row_px' (image row) attribute: the sphere fits keep the stripe-segment end "
                     "rows, which read mm off a sphere's limb (PS reads large)")
    if "sigma_m" not in scan.attributes:
        notes.append("the cloud has no 'sigma_m' attribute: point weights and noise scales come from the fit residuals")
    if reg.fitness < 0.95:
        notes.append(f"only {reg.fitness:.1%} of the scan lies within {reg.inlier_distance_m * 1e3:.1f} mm of the "
                     "registered model: the scan is distorted (calibration?) or holds other objects")
    doc = {
        "schema": REPORT_SCHEMA,
        "verdict": "PASS" if not failed else "FAIL",
        "header": {
            "report_created_utc": _now_utc(), "report_software_version": __version__,
            "cloud": {"path": str(scan.path), "sha256": scan.sha256, "n_points": int(scan.xyz.shape[0]),
                      "attributes": sorted(scan.attributes)},
            "metadata_file": None if scan.meta_path is None else str(scan.meta_path),
            "device_serial": scan.meta.get("device_serial"), "device_name": scan.meta.get("device_name"),
            "calibration_checksum": scan.meta.get("calibration_checksum"),
            "cloud_software_version": scan.meta.get("software_version"),
            "cloud_created_utc": scan.meta.get("created_utc"), "cloud_source": scan.meta.get("source"),
            "cloud_blur_correction": scan.meta.get("blur_correction"),
            "water": scan.meta.get("water"),
            "jig": {"name": jig.name, "source": jig.source},
        },
        "summary": {"n_toleranced": len(tol), "n_pass": len(tol) - len(failed), "n_fail": len(failed),
                    "failed": failed},
        "features": [f.to_dict() for f in feats],
        "registration": reg.to_dict(),
        "deviation": dev.to_dict(),
        "notes": notes,
    }
    return doc, {"p_body": scan.xyz, "p_jig": p_jig, "origin_jig": origin, "dev": dev, "features": feats}


# ------------------------------------------------------------------------------------------
# figures
# ------------------------------------------------------------------------------------------

def _png(fig) -> bytes:
    return png_bytes(fig, dpi=100)


def _figures(doc, arrays) -> list[tuple[str, bytes, str]]:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    dev = arrays["dev"]
    figs = []
    v = dev.valid
    p = arrays["p_body"]
    rng = np.random.default_rng(0)
    idx = np.flatnonzero(v)
    if idx.size > 150_000:
        idx = rng.choice(idx, 150_000, replace=False)
    d_mm = dev.signed_m[idx] * 1e3
    rms = doc["deviation"]["summary"].get("rms_mm", 1.0) or 1.0
    lim = 3.0 * rms
    az = np.degrees(np.arctan2(p[idx, 1], p[idx, 0]))
    el = np.degrees(np.arctan2(p[idx, 2], np.hypot(p[idx, 0], p[idx, 1])))
    fig, ax = plt.subplots(figsize=(12, 4.2))
    sc = ax.scatter(az, el, c=np.clip(d_mm, -lim, lim), s=0.3, cmap="coolwarm", vmin=-lim, vmax=lim, rasterized=True)
    ax.set_xlabel("azimuth from the scanner (body frame), deg")
    ax.set_ylabel("elevation, deg")
    ax.invert_xaxis()
    fig.colorbar(sc, ax=ax, label="signed deviation from the model, mm (+ outside)")
    ax.set_title(f"Deviation map ({idx.size} points, colour clipped at ±3 RMS = ±{lim:.2f} mm)")
    figs.append(("deviation_map.png", _png(fig), "Signed cloud-to-model deviation over the scan, seen from the scanner"))

    for key, xname, xlab, fname, cap in (
            ("by_range", ("range_lo_m", "range_hi_m"), "range, m", "error_vs_range.png",
             "Error against range: mean (bias) ± standard deviation, RMS, and the RMS the points' own σ predicts"),
            ("by_incidence", ("incidence_lo_deg", "incidence_hi_deg"), "incidence angle, deg", "error_vs_incidence.png",
             "Error against incidence angle (same quantities)")):
        rows = doc["deviation"][key]
        fig, ax = plt.subplots(figsize=(7, 4))
        if rows:
            x = np.array([0.5 * (r[xname[0]] + r[xname[1]]) for r in rows])
            mean = np.array([r["mean_mm"] for r in rows])
            sd = np.array([r["std_mm"] for r in rows])
            ax.fill_between(x, mean - sd, mean + sd, alpha=0.25, label="mean ± std")
            ax.plot(x, mean, "o-", label="mean (bias)")
            ax.plot(x, [r["rms_mm"] for r in rows], "s--", label="RMS")
            if "sigma_reported_rms_mm" in rows[0]:
                ax.plot(x, [r["sigma_reported_rms_mm"] for r in rows], "k:", label="reported σ (along the normal)")
            ax.legend()
        ax.axhline(0, color="0.5", lw=0.8)
        ax.set_xlabel(xlab)
        ax.set_ylabel("signed deviation, mm")
        ax.grid(alpha=0.3)
        figs.append((fname, _png(fig), cap))

    fig, ax = plt.subplots(figsize=(7, 4))
    if d_mm.size:
        ax.hist(d_mm, bins=120, range=(-lim * 1.5, lim * 1.5), density=True, alpha=0.7, label="scan")
        s = np.std(d_mm)
        xs = np.linspace(-lim * 1.5, lim * 1.5, 300)
        ax.plot(xs, np.exp(-0.5 * ((xs - d_mm.mean()) / s) ** 2) / (s * np.sqrt(2 * np.pi)), "k-",
                label=f"normal, σ = {s:.2f} mm")
        ax.legend()
    ax.set_xlabel("signed deviation, mm")
    ax.set_ylabel("density")
    figs.append(("deviation_histogram.png", _png(fig), "Histogram of the signed deviations within the trust distance"))

    fr = [f for f in doc["features"] if f.get("tolerance_mm") is not None or f.get("tolerance_deg") is not None]
    fig, ax = plt.subplots(figsize=(9, 0.35 * len(fr) + 1.2))
    for k, f in enumerate(fr):
        u = "mm" if "tolerance_mm" in f else "deg"
        tol, dv, U = f[f"tolerance_{u}"], f[f"deviation_{u}"], f[f"uncertainty_{u}"]
        if dv is None:
            ax.text(0, k, "not measured", va="center", ha="center", color="#b00")
            continue
        form = f["kind"] in ("sphere_form", "flatness")
        ratio = dv / tol
        colour = "#2a7" if f["pass"] else "#c33"
        ax.barh(k, ratio, color=colour, height=0.6)
        if U is not None:
            ax.errorbar(ratio, k, xerr=U / tol, fmt="none", ecolor="k", capsize=3)
        if form:
            ax.plot([ratio], [k], "k|")
    ax.axvline(1, color="k", ls="--", lw=0.8)
    ax.axvline(-1, color="k", ls="--", lw=0.8)
    ax.set_yticks(range(len(fr)), [f["name"] for f in fr])
    ax.invert_yaxis()
    ax.set_xlabel("deviation / tolerance (bars), expanded uncertainty k = 2 (whiskers)")
    figs.append(("features.png", _png(fig), "Every toleranced feature: deviation in units of its tolerance"))
    return figs


# ------------------------------------------------------------------------------------------
# writing
# ------------------------------------------------------------------------------------------

def _text(x) -> str:
    """A header field as text: ``"—"`` when absent."""
    return DASH if x is None else str(x)


def _verdict(doc) -> Markup:
    return Markup('<span class="{}">{}</span>').format("ok" if doc["verdict"] == "PASS" else "bad", doc["verdict"])


def _feature_rows(doc) -> list:
    """One row a feature; a feature that could not be measured says so, and the note says why."""
    rows = []
    for f in doc["features"]:
        u = "deg" if any(k.endswith("_deg") for k in f if k.startswith("nominal")) else "mm"
        ok = f["pass"]
        cls = "" if ok is None else ("ok" if ok else "bad")
        unmeasured = f.get(f"measured_{u}") is None and (f["message"] or f["decision_iso14253_1"] == "not measured")
        note = f["message"]
        if f["kind"] == "plane" and not f["message"]:
            d = f.get("details") or {}
            note = (f"plane: normal {num(d.get('tilt_from_model_deg'), 3, why='not fitted')} ° and "
                    f"{num(d.get('offset_from_model_mm'), decimals=3, why='not fitted')} mm from the model's")
        rows.append([
            Markup('<span title="{}">{}</span>').format(f["description"], f["name"]), f["kind"],
            num(f.get(f"nominal_{u}"), decimals=3),
            num(f.get(f"measured_{u}"), decimals=3, why=("see note" if note else "no value") if unmeasured else None),
            num(f.get(f"deviation_{u}"), decimals=3), num(f.get(f"uncertainty_{u}"), decimals=3),
            num(f.get(f"tolerance_{u}"), decimals=3), u,
            Markup('<span class="{}">{}</span>').format(cls, DASH if ok is None else ("PASS" if ok else "FAIL")),
            _text(f["decision_iso14253_1"]), num(f["n_points"]), num(f["fit_rms_mm"], decimals=3),
            note])
    return rows


def _face_size(b) -> Markup:
    """The boss face's measured width along x and y, mm ± 1-σ; an axis whose two edges are not both
    determined is "not measured", with the edges' reasons."""
    w = b.get("width_mm") or {}
    parts = []
    for ax in ("x", "y"):
        if w.get(ax) is not None:
            parts.append(f"{ax} {num(w[ax], decimals=2, sigma=w.get(f'sigma_{ax}'))}")
            continue
        why = "; ".join(f"{k} edge: {e.get('message') or 'not determined'}" for k, e in b["edges"].items()
                        if k[1:] == ax and not e.get("ok")) or "its edges are not determined"
        parts.append(f"{ax} {not_measured(why)}")
    return Markup("<br>").join(parts)


def _edge(k, e) -> str:
    if not e.get("ok"):
        return f"{k}{NBSP}not{NBSP}determined"
    return (f"{k}{NBSP}{num(e['offset_mm'], decimals=2, sigma=e['sigma_mm'])}"
            + (f"{NBSP}(wall)" if e["n_wall_points"] > 3 else ""))


def _boss_rows(doc) -> list:
    rows = []
    for f in doc["features"]:
        for name, b in (f.get("details", {}).get("bosses") or {}).items():
            if not b.get("ok"):
                why = not_measured(b.get("message") or "no reason recorded")
                rows.append([name, f["name"], DASH, DASH, DASH, DASH, why])
                continue
            rows.append([name, f["name"], vec(b["centre_minus_nominal_mm"], decimals=3),
                         vec(b["centre_sigma_jig_mm"], decimals=3),
                         Markup("<br>").join(_edge(k, v) for k, v in b["edges"].items()), _face_size(b),
                         f"face RMS {num(b['face_rms_mm'], decimals=2, unit='mm')}, {b['n_face_points']} points"])
    return rows


def _bins(rows, a, b, unit) -> Markup:
    return table([f"{unit} from", "to", "n", "mean, mm", "std, mm", "RMS, mm", "p95 |dev|, mm", "reported σ, mm",
                  "std / reported"],
                 [[num(r[a], decimals=2), num(r[b], decimals=2), num(r["n"]), num(r["mean_mm"], decimals=3),
                   num(r["std_mm"], decimals=3), num(r["rms_mm"], decimals=3), num(r["p95_abs_mm"], decimals=3),
                   num(r.get("sigma_reported_rms_mm"), decimals=3, why="the cloud has no sigma_m"),
                   num(r.get("rms_over_reported"), decimals=2, why="the cloud has no sigma_m")] for r in rows],
                 align="r")


#: The deviation summary's keys as a reader sees them.
_DEVIATION_LABELS = {
    "n": "points compared", "mean_mm": "mean (bias)", "std_mm": "standard deviation", "rms_mm": "RMS",
    "p95_abs_mm": "95th percentile of |deviation|", "median_abs_mm": "median |deviation|",
    "sigma_reported_rms_mm": "RMS of the points' reported σ", "rms_over_reported": "RMS / reported σ",
    "n_total": "points in the cloud", "n_beyond_trust": "points beyond the trust distance"}


def _html(doc, figs) -> str:
    hd = doc["header"]
    w = hd.get("water") or {}
    blur = hd.get("cloud_blur_correction")
    s = doc["summary"]
    head_rows = [
        ("verdict", Markup("<b>{}</b> ({} of {} toleranced features pass)").format(_verdict(doc), s["n_pass"],
                                                                                 s["n_toleranced"])),
        ("report created (UTC)", _text(hd["report_created_utc"])),
        ("report software", f"ulscal {hd['report_software_version']}"),
        ("cloud", Markup("<code>{}</code> ({} points, sha256 {}…)").format(
            hd["cloud"]["path"], hd["cloud"]["n_points"], hd["cloud"]["sha256"][:16])),
        ("device serial", _text(hd["device_serial"])), ("device", _text(hd["device_name"])),
        ("calibration checksum", _text(hd["calibration_checksum"])),
        ("cloud made by", f"{_text(hd['cloud_software_version'])} at {_text(hd['cloud_created_utc'])} "
                          f"from {_text(hd['cloud_source'])}"),
        ("stripe blur correction", {True: "yes", False: "no"}.get(blur, _text(blur))),
        ("water", f"{num(w.get('temperature_c'), unit='°C')}, {num(w.get('salinity_psu'), unit='PSU')}, "
                  f"n = {num(w.get('n_water'), 5)}"),
        ("jig model", Markup("{} (<code>{}</code>)").format(hd["jig"]["name"], hd["jig"]["source"])),
    ]
    reg = doc["registration"]
    same = sum(v["same_pose"] for v in reg["verify"])
    reg_rows = [("coarse start", _text(reg["coarse"])), ("fitness", num(reg["fitness"], decimals=3)),
                ("inlier RMSE", num(reg["inlier_rmse_mm"], decimals=3, unit="mm")),
                ("inlier distance", num(reg["inlier_distance_mm"], decimals=3, unit="mm")),
                ("points used", num(reg["n_points"])),
                ("σ scanner position", num(reg["sigma_position_mm"], decimals=4, unit="mm")),
                ("σ rotation", num(reg["sigma_rotation_deg"], decimals=5, unit="°")),
                ("conditioning", num(reg["conditioning"], 3)),
                ("restarts back to the same pose",
                 f"{same} of {len(reg['verify'])} (spread {num(reg['spread_mm'], 3, unit='mm')}, "
                 f"{num(reg['spread_deg'], 3, unit='°')})")]
    dv = doc["deviation"]
    dev_rows = [(_DEVIATION_LABELS.get(k, k), num(v, decimals=3, unit="mm" if k.endswith("_mm") else ""))
                for k, v in dv["summary"].items()]
    fig_html = Markup("").join(figure(png, cap, file=name) for name, png, cap in figs)
    notes = Markup("<ul>{}</ul>").format(Markup("").join(Markup("<li>{}</li>").format(n) for n in doc["notes"])
                                         or Markup("<li>none</li>"))
    sections = [
        ("features", "Features", table(
            ["feature", "kind", "nominal", "measured", "deviation", "U (k=2)", "tolerance", "unit", "result",
             "ISO 14253-1", "points", "fit RMS, mm", "note"], _feature_rows(doc), align="llrrrrrlllrrw")),
        ("bosses", "Boss centres (length features)",
         Markup("<p>Centre minus nominal and its 1-σ (jig frame x, y, z, mm); edges: outward offset from nominal "
                "± 1-σ, mm, \"(wall)\" where the lit side wall fixes it; measured face size ± 1-σ, mm (nominal "
                "30 × 30 mm): a size along an axis is measured only when both of its edges are.</p>")
         + table(["boss", "feature", "centre − nominal, mm", "σ, mm", "edges, mm", "face size, mm", "fit"],
                 _boss_rows(doc), align="llrrllw")),
        ("registration", "Registration", kv_table(reg_rows) + Markup("<h3>T_jig_body</h3>")
         + matrix_table(reg["T_jig_body"], decimals=6,
                        note="rotation (upper 3 × 3) and translation (last column, m)")),
        ("deviation", "Deviation from the model",
         Markup("<p>Range from: {}; incidence from: {}; points farther than {} mm from the model are left out.</p>")
         .format(dv["range_source"], dv["incidence_source"], num(dv["trust_mm"], decimals=1))
         + kv_table(dev_rows)
         + Markup("<h3>By range</h3>") + _bins(dv["by_range"], "range_lo_m", "range_hi_m", "range, m")
         + Markup("<h3>By incidence angle</h3>")
         + _bins(dv["by_incidence"], "incidence_lo_deg", "incidence_hi_deg", "incidence, deg")),
        ("figures", "Figures", fig_html),
        ("notes", "Notes", notes),
    ]
    return page(f"Jig report — {hd['jig']['name']} — {doc['verdict']}", sections,
                heading=Markup("Test-jig measurement report: {}").format(_verdict(doc)),
                intro=[Markup("The same numbers are in <code>report.json</code> (schema {}). Uncertainties are "
                              "expanded (k = 2); a feature passes when |measured − nominal| ≤ tolerance (measured "
                              "− nominal ≤ tolerance for the form errors PF and F); the ISO 14253-1 decision also "
                              "takes the uncertainty into account.").format(doc["schema"])],
                header_table=kv_table(head_rows))


#: The files `write_report` writes into its folder (fnmatch patterns), for
#: `ulscal.io.files.refuse_overwriting_inputs`.
REPORT_FILES = ("report.json", "report.html", "*.png")


#: The deviation cloud of a report: the registered points in the jig frame with their signed
#: deviation from the model — a PLY that CloudCompare opens with ``deviation_m`` as a scalar field.
DEVIATION_CLOUD = "deviation.ply"


def deviation_cloud(arrays) -> dict:
    """The cloud of `DEVIATION_CLOUD` from `build_report`'s arrays: ``xyz`` (N, 3) the points in the
    jig frame (m), ``deviation_m`` (N,) signed distance to the model (m, + outside), ``object_index``
    (N,) the jig object of the nearest surface, ``within_trust`` (N,) 1 where the point counted."""
    dev = arrays["dev"]
    return {"xyz": np.asarray(arrays["p_jig"], dtype=np.float64), "deviation_m": np.asarray(dev.signed_m),
            "object_index": np.asarray(dev.object_index, dtype=np.int32),
            "within_trust": np.asarray(dev.valid, dtype=np.uint8)}


def write_report(out_dir, doc, figs, deviation=None) -> dict:
    """Write ``report.json``, ``report.html``, the PNGs and, given ``deviation`` (`deviation_cloud`),
    the deviation cloud into ``out_dir`` (created); returns paths."""
    from ulscal.io.clouds import write_cloud
    from ulscal.io.files import atomic_write_bytes, atomic_write_text, to_plain

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for name, png, _ in figs:
        atomic_write_bytes(out / name, png)
    if deviation is not None:
        write_cloud(out / DEVIATION_CLOUD, deviation)
        doc["deviation_cloud"] = {"file": DEVIATION_CLOUD, "frame": "jig", "scalar_fields": ["deviation_m",
                                  "object_index", "within_trust"]}
    doc["figures"] = [name for name, _, _ in figs]
    plain = to_plain(doc, nonfinite="null")
    atomic_write_text(out / "report.json", json.dumps(plain, indent=2, allow_nan=False) + "\n")
    atomic_write_text(out / "report.html", _html(plain, figs))
    paths = {"json": out / "report.json", "html": out / "report.html", "figures": [out / n for n, _, _ in figs],
             "deviation_cloud": None if deviation is None else out / DEVIATION_CLOUD}
    for f in [paths["json"], paths["html"], *paths["figures"]]:
        f.chmod(0o644)                 # the atomic writer's temp files are private; a report is not
    return paths


def summary_table(doc) -> str:
    """A plain-text table of the features and the verdict (what the CLI prints)."""
    lines = [f"{'feature':20s} {'nominal':>10s} {'measured':>10s} {'deviation':>10s} {'U(k=2)':>8s} {'tol':>7s}  result"]
    for f in doc["features"]:
        u = "deg" if f.get("nominal_deg") is not None or f.get("tolerance_deg") is not None else "mm"

        def g(k, fmt="{:10.3f}"):
            v = f.get(f"{k}_{u}")
            return fmt.format(v) if v is not None else " " * (len(fmt.format(0.0)) - 1) + "—"
        res = "—" if f["pass"] is None else ("PASS" if f["pass"] else "FAIL")
        msg = f"  ({f['message']})" if f["message"] and f["pass"] is False else ""
        lines.append(f"{f['name']:20s} {g('nominal')} {g('measured')} {g('deviation')} {g('uncertainty', '{:8.3f}')} "
                     f"{g('tolerance', '{:7.3f}')}  {res} {u if f['pass'] is not None else ''}{msg}")
    s = doc["summary"]
    lines.append(f"verdict: {doc['verdict']} ({s['n_pass']}/{s['n_toleranced']} toleranced features pass"
                 + (f"; failed: {', '.join(s['failed'])}" if s["failed"] else "") + ")")
    return "\n".join(lines)


def run_report(cloud_path, jig, out_dir, meta=None, *, coarse: str = "auto", seed: int = 0, T_init=None,
               progress=None) -> dict:
    """The whole report stage: read and check the cloud, register, measure, compare, write.

    Parameters
    ----------
    cloud_path : str or Path
        The scan (PLY / E57 / LAS, body frame, m).
    jig : str or Path or JigModel
        Built-in jig name (``"test_jig"``), a model file, or a loaded model.
    out_dir : str or Path
        Where ``report.json``, ``report.html`` and the PNGs go (created).
    meta : str or Path or dict, optional
        The cloud's metadata (default: its ``<cloud>.meta.json`` sidecar, if any).
    coarse : {"auto", "mount", "fpfh"}
        Coarse registration (`ulscal.metrology.registration.register`).
    seed : int
        Seeds the registration's subsamples and restarts (the report is reproducible).
    T_init : array_like, shape (4, 4), optional
        Initial ``T_jig_body`` instead of the model's mounting pose.
    progress : callable, optional
        ``progress(message)`` for each stage.

    Returns
    -------
    dict
        The report document (as written to ``report.json``), with ``"paths"`` added.

    Raises
    ------
    CloudInputError, MetaError, RegistrationError, JigModelError
        When no report can be made (the CLI exits with code 2).
    """
    from ulscal.jigs.models import JigModel, load_jig
    from ulscal.metrology.scan import load_scan

    jig_m = jig if isinstance(jig, JigModel) else load_jig(jig)
    scan = load_scan(cloud_path, meta)
    doc, arrays = build_report(scan, jig_m, coarse=coarse, seed=seed, T_init=T_init, progress=progress)
    if progress:
        progress("writing the report")
    figs = _figures(doc, arrays)
    paths = write_report(out_dir, doc, figs, deviation=deviation_cloud(arrays))
    doc = json.loads(Path(paths["json"]).read_text(encoding="utf-8"))
    doc["paths"] = {"json": str(paths["json"]), "html": str(paths["html"]), "figures": [str(p) for p in paths["figures"]],
                    "deviation_cloud": str(paths["deviation_cloud"])}
    return doc
