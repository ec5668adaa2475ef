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
- ``report.html``: the same numbers, self-contained (the PNGs embedded as base64);
- ``deviation_map.png``, ``error_vs_range.png``, ``error_vs_incidence.png``,
  ``deviation_histogram.png``, ``features.png``.
"""

from __future__ import annotations

import base64
import datetime
import html
import io
import json
from pathlib import Path

import numpy as np

from ulscal import __version__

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
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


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

def _esc(x) -> str:
    return html.escape("—" if x is None else str(x))


def _num(x, digits=3) -> str:
    if x is None:
        return "—"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    try:
        return f"{float(x):.{digits}f}"
    except (TypeError, ValueError):
        return _esc(x)


def _table(header, rows) -> str:
    h = "".join(f"<th>{_esc(c)}</th>" for c in header)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>"


def _html(doc, figs) -> str:
    hd = doc["header"]
    w = hd.get("water") or {}
    head_rows = [
        ("verdict", f'<b class="{"ok" if doc["verdict"] == "PASS" else "bad"}">{doc["verdict"]}</b> '
                    f'({doc["summary"]["n_pass"]} of {doc["summary"]["n_toleranced"]} toleranced features pass)'),
        ("report created (UTC)", _esc(hd["report_created_utc"])),
        ("report software", _esc(f"ulscal {hd['report_software_version']}")),
        ("cloud", _esc(f"{hd['cloud']['path']} ({hd['cloud']['n_points']} points, sha256 {hd['cloud']['sha256'][:16]}…)")),
        ("device serial", _esc(hd["device_serial"])), ("device", _esc(hd["device_name"])),
        ("calibration checksum", _esc(hd["calibration_checksum"])),
        ("cloud made by", _esc(f"{hd['cloud_software_version']} at {hd['cloud_created_utc']} from {hd['cloud_source']}")),
        ("stripe blur correction", _esc({True: "yes", False: "no"}.get(hd.get("cloud_blur_correction"),
                                                                       str(hd.get("cloud_blur_correction"))))),
        ("water", _esc(f"{w.get('temperature_c')} °C, {w.get('salinity_psu')} PSU, n = {w.get('n_water')}")),
        ("jig model", _esc(f"{hd['jig']['name']} ({hd['jig']['source']})")),
    ]
    feat_rows = []
    for f in doc["features"]:
        u = "deg" if any(k.endswith("_deg") for k in f if k.startswith("nominal")) else "mm"
        ok = f["pass"]
        cls = "" if ok is None else ("ok" if ok else "bad")
        feat_rows.append([
            f'<span title="{_esc(f["description"])}">{_esc(f["name"])}</span>', _esc(f["kind"]),
            _num(f.get(f"nominal_{u}")), _num(f.get(f"measured_{u}")), _num(f.get(f"deviation_{u}")),
            _num(f.get(f"uncertainty_{u}")), _num(f.get(f"tolerance_{u}")), _esc(u),
            f'<span class="{cls}">{"—" if ok is None else ("PASS" if ok else "FAIL")}</span>',
            _esc(f["decision_iso14253_1"]), _num(f["n_points"]), _num(f["fit_rms_mm"]), _esc(f["message"])])
    reg = doc["registration"]
    reg_rows = [("coarse start", _esc(reg["coarse"])), ("fitness", _num(reg["fitness"])),
                ("inlier RMSE, mm", _num(reg["inlier_rmse_mm"])), ("inlier distance, mm", _num(reg["inlier_distance_mm"])),
                ("points used", _num(reg["n_points"])), ("σ scanner position, mm", _num(reg["sigma_position_mm"], 4)),
                ("σ rotation, deg", _num(reg["sigma_rotation_deg"], 5)), ("conditioning", _esc(f"{reg['conditioning']:.3g}")),
                ("restarts back to the same pose", _esc(f"{sum(v['same_pose'] for v in reg['verify'])} of {len(reg['verify'])} "
                                                       f"(spread {reg['spread_mm']:.2e} mm, {reg['spread_deg']:.2e}°)")),
                ("T_jig_body", "<code>" + _esc(np.array2string(np.asarray(reg["T_jig_body"]), precision=6)) + "</code>")]
    dv = doc["deviation"]
    s = dv["summary"]
    dev_rows = [(_esc(k), _num(v)) for k, v in s.items()]

    def bins(rows, a, b, unit):
        return _table([f"{unit} from", "to", "n", "mean, mm", "std, mm", "RMS, mm", "p95 |dev|, mm", "reported σ, mm",
                       "std / reported"],
                      [[_num(r[a], 2), _num(r[b], 2), _num(r["n"]), _num(r["mean_mm"]), _num(r["std_mm"]),
                        _num(r["rms_mm"]), _num(r["p95_abs_mm"]), _num(r.get("sigma_reported_rms_mm")),
                        _num(r.get("rms_over_reported"), 2)] for r in rows])

    boss_rows = []
    for f in doc["features"]:
        for name, b in (f.get("details", {}).get("bosses") or {}).items():
            if not b.get("ok"):
                boss_rows.append([_esc(name), _esc(f["name"]), "—", "—", "—", "—", _esc(b.get("message"))])
                continue
            e = b["edges"]
            boss_rows.append([_esc(name), _esc(f["name"]),
                              _esc(", ".join(f"{x:+.3f}" for x in b["centre_minus_nominal_mm"])),
                              _esc(", ".join(f"{x:.3f}" for x in b["centre_sigma_jig_mm"])),
                              _esc(", ".join(f"{k} {v['offset_mm']:+.2f}±{v['sigma_mm']:.2f}" + (" (wall)" if v["n_wall_points"] > 3 else "")
                                             for k, v in e.items())),
                              _esc(f"{b['width_mm'].get('x', float('nan')):.2f} × {b['width_mm'].get('y', float('nan')):.2f}"),
                              _esc(f"face RMS {b['face_rms_mm']:.2f} mm, {b['n_face_points']} pts")])
    fig_html = "".join(
        f'<figure><img alt="{_esc(cap)}" src="data:image/png;base64,{base64.b64encode(png).decode("ascii")}">'
        f'<figcaption>{_esc(cap)} <span class="file">({_esc(name)})</span></figcaption></figure>' for name, png, cap in figs)
    notes = "".join(f"<li>{_esc(n)}</li>" for n in doc["notes"]) or "<li>none</li>"
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>Jig report — {_esc(hd['jig']['name'])} — {_esc(doc['verdict'])}</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 2em auto; max-width: 82em; color: #222; }}
table {{ border-collapse: collapse; margin: 0.8em 0; font-size: 0.92em; }}
th, td {{ border: 1px solid #bbb; padding: 0.2em 0.5em; text-align: right; }}
th {{ background: #eee; }} td:first-child, th:first-child {{ text-align: left; }}
figure {{ display: inline-block; margin: 0.5em; vertical-align: top; }} figure img {{ max-width: 100%; }}
figcaption {{ font-size: 0.9em; color: #444; max-width: 50em; }} .file {{ color: #888; }}
.ok {{ color: #075; font-weight: bold; }} .bad {{ color: #b00; font-weight: bold; }}
</style></head><body>
<h1>Test-jig measurement report: <span class="{"ok" if doc["verdict"] == "PASS" else "bad"}">{_esc(doc['verdict'])}</span></h1>
<p>The same numbers are in <code>report.json</code> (schema {_esc(doc['schema'])}). Uncertainties are expanded (k = 2);
a feature passes when |measured − nominal| ≤ tolerance (measured − nominal ≤ tolerance for the form errors PF and F);
the ISO 14253-1 decision also takes the uncertainty into account.</p>
{_table(("", ""), head_rows)}
<h2>Features</h2>
{_table(["feature", "kind", "nominal", "measured", "deviation", "U (k=2)", "tolerance", "unit", "result", "ISO 14253-1",
         "points", "fit RMS, mm", "note"], feat_rows)}
<h2>Boss centres (length features)</h2>
<p>Centre minus nominal and its 1-σ (jig frame x, y, z, mm); edges: outward offset from nominal ± 1-σ, "(wall)" where the
lit side wall fixes it; measured face size (nominal 30 × 30 mm).</p>
{_table(["boss", "feature", "centre − nominal, mm", "σ, mm", "edges, mm", "face, mm", "fit"], boss_rows)}
<h2>Registration</h2>
{_table(("", ""), reg_rows)}
<h2>Deviation from the model</h2>
<p>Range from: {_esc(dv['range_source'])}; incidence from: {_esc(dv['incidence_source'])};
points farther than {_num(dv['trust_mm'], 1)} mm from the model are left out.</p>
{_table(("", ""), dev_rows)}
{bins(dv['by_range'], 'range_lo_m', 'range_hi_m', 'range, m')}
{bins(dv['by_incidence'], 'incidence_lo_deg', 'incidence_hi_deg', 'incidence, deg')}
{fig_html}
<h2>Notes</h2><ul>{notes}</ul>
</body></html>
"""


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
