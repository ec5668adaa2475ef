"""`ulscal report`: files, self-contained HTML, JSON keys and header, exit codes 0 / 1 / 2."""

from __future__ import annotations

import json
import re
from functools import lru_cache

import numpy as np
import pytest

from ulscal.cli.main import main
from ulscal.io.clouds import write_cloud
from ulscal.jigs.models import load_jig
from ulscal.metrology import run_report
from ulscal.metrology.scan import META_SCHEMA
from ulscal.metrology.synthetic import simulate_jig_scan

META = {"schema": META_SCHEMA, "device_serial": "ULS100-SIM-0001", "device_name": "uls100",
        "calibration_checksum": "sha256:5eed", "water": {"temperature_c": 10.0, "salinity_psu": 35.0, "n_water": 1.3406},
        "software_version": "0.1.0", "created_utc": "2026-01-02T03:04:05Z", "source": "capture.ulsraw",
        "n_points": 0, "n_profiles": 0}


@lru_cache(maxsize=None)
def _scan():
    return simulate_jig_scan(load_jig("test_jig"), seed=3, step_deg=0.2)


def _jig_file(tmp_path, name, **tol):
    """A copy of the test jig with some tolerances changed (a lab's own acceptance limits)."""
    doc = json.loads(open(load_jig("test_jig").source, encoding="utf-8").read())
    for f in doc["features"]:
        for key, value in tol.items():
            if f["name"] == key or (key == "lengths" and f["kind"] == "length"):
                f["tolerance_mm"] = value
    p = tmp_path / f"{name}.json"
    p.write_text(json.dumps(doc))
    return p


@pytest.fixture(scope="module")
def cloud(tmp_path_factory):
    d = tmp_path_factory.mktemp("scan")
    p = write_cloud(d / "scan.ply", _scan().cloud)
    (d / "scan.ply.meta.json").write_text(json.dumps({**META, "n_points": int(_scan().cloud["xyz"].shape[0])}))
    return p


def test_passing_report_files_header_keys_and_exit_0(cloud, tmp_path, capsys):
    jig = _jig_file(tmp_path, "lab_limits", lengths=3.0, F=15.0)
    out = tmp_path / "rep"
    assert main(["report", str(cloud), "--jig", str(jig), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "verdict: PASS" in text and "L_far_V3" in text and "SD" in text
    for f in ("report.html", "report.json", "deviation_map.png", "error_vs_range.png", "error_vs_incidence.png",
              "deviation_histogram.png", "features.png"):
        assert (out / f).stat().st_size > 1000, f
    doc = json.loads((out / "report.json").read_text())
    assert doc["schema"] == "ulscal.jigreport/1" and doc["verdict"] == "PASS"
    h = doc["header"]
    assert h["device_serial"] == "ULS100-SIM-0001" and h["calibration_checksum"] == "sha256:5eed"
    assert h["water"] == META["water"] and h["cloud_software_version"] == "0.1.0"
    assert h["report_software_version"] and h["report_created_utc"].endswith("Z")
    assert h["cloud"]["n_points"] == _scan().cloud["xyz"].shape[0] and len(h["cloud"]["sha256"]) == 64
    names = [f["name"] for f in doc["features"]]
    assert names == [f.name for f in load_jig(jig).features]
    for f in doc["features"]:
        if f["kind"] in ("plane",):
            continue
        u = "deg" if f["kind"] == "angle" else "mm"
        for k in ("nominal", "measured", "deviation", "tolerance", "uncertainty"):
            assert f"{k}_{u}" in f, (f["name"], k)
        assert f[f"deviation_{u}"] == pytest.approx(f[f"measured_{u}"] - f[f"nominal_{u}"])
        assert f["pass"] is True and f["n_points"] > 100 and f["fit_rms_mm"] > 0
    r = doc["registration"]
    assert r["fitness"] > 0.97 and r["spread_mm"] < 0.1 and len(r["T_jig_body"]) == 4
    dv = doc["deviation"]
    assert dv["by_range"] and dv["by_incidence"] and dv["incidence_source"] == "cloud"
    assert all(0.5 < b["rms_over_reported"] < 1.5 for b in dv["by_range"] if b["n"] > 1000)
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 5
    assert not re.search(r'(src|href)="(?!data:|#)', html)                # self-contained (in-page links only)
    assert "ULS100-SIM-0001" in html and "PASS" in html and "L_near_H1" in html


def test_failing_report_json_output_and_exit_1(cloud, tmp_path, capsys):
    jig = _jig_file(tmp_path, "strict_F", F=1.0)
    out = tmp_path / "rep"
    assert main(["report", str(cloud), "--jig", str(jig), "--out", str(out), "--json",
                 "--meta", str(cloud) + ".meta.json"]) == 1
    doc = json.loads(capsys.readouterr().out)
    assert doc["verdict"] == "FAIL" and "F" in doc["summary"]["failed"]
    f = next(x for x in doc["features"] if x["name"] == "F")
    assert f["pass"] is False and f["measured_mm"] > f["nominal_mm"] + f["tolerance_mm"]


def test_python_entry_point_without_sidecar(tmp_path):
    p = write_cloud(tmp_path / "bare.ply", _scan().cloud)
    doc = run_report(p, "test_jig", tmp_path / "rep")
    assert doc["header"]["device_serial"] == "unknown" and doc["header"]["water"]["salinity_psu"] == "unknown"
    assert any("no metadata" in n for n in doc["notes"])
    assert doc["paths"]["html"].endswith("report.html")
    assert doc["verdict"] in ("PASS", "FAIL")


def test_errors_exit_2_with_a_message(cloud, tmp_path, capsys):
    out = str(tmp_path / "rep")
    assert main(["report", str(tmp_path / "missing.ply"), "--jig", "test_jig", "--out", out]) == 2
    assert "no such cloud file" in capsys.readouterr().err
    small = write_cloud(tmp_path / "small.ply", {"xyz": np.random.default_rng(0).normal(size=(20, 3))})
    assert main(["report", str(small), "--jig", "test_jig", "--out", out]) == 2
    assert "usable points" in capsys.readouterr().err
    other = write_cloud(tmp_path / "other.ply", {"xyz": np.random.default_rng(1).normal([3, 0, 0], 0.4, (5000, 3))})
    assert main(["report", str(other), "--jig", "test_jig", "--out", out, "--coarse", "mount"]) == 2
    assert "jig model" in capsys.readouterr().err
    bad = tmp_path / "bad.meta.json"
    bad.write_text('{"schema": "something/else"}')
    assert main(["report", str(cloud), "--jig", "test_jig", "--out", out, "--meta", str(bad)]) == 2
    assert "schema" in capsys.readouterr().err
    assert main(["report", str(small), "--jig", "no_such_jig", "--out", out]) == 2
    assert "no jig model" in capsys.readouterr().err


def test_the_deviation_cloud_reads_in_open3d_with_its_scalar_field(cloud, tmp_path, capsys):
    # what CloudCompare opens: the registered points in the jig frame with deviation_m per point,
    # read here by an independent reader (Open3D's tensor API) and checked against report.json
    import numpy as np
    import open3d as o3d

    jig = _jig_file(tmp_path, "lab_limits", lengths=3.0, F=15.0)
    out = tmp_path / "rep"
    assert main(["report", str(cloud), "--jig", str(jig), "--out", str(out)]) == 0
    assert "deviation cloud" in capsys.readouterr().out
    doc = json.loads((out / "report.json").read_text())
    assert doc["deviation_cloud"]["file"] == "deviation.ply" and doc["deviation_cloud"]["frame"] == "jig"
    pc = o3d.t.io.read_point_cloud(str(out / "deviation.ply"))
    dev = pc.point["deviation_m"].numpy().ravel()
    ok = pc.point["within_trust"].numpy().ravel().astype(bool)
    p = pc.point["positions"].numpy()
    assert p.shape == (doc["header"]["cloud"]["n_points"], 3) and dev.shape == (p.shape[0],)
    s = doc["deviation"]["summary"]
    assert ok.sum() == s["n_total"] - s["n_beyond_trust"]
    assert np.sqrt(np.mean(dev[ok] ** 2)) * 1e3 == pytest.approx(s["rms_mm"], rel=1e-6)
    assert np.all(np.abs(dev[ok]) <= doc["deviation"]["trust_mm"] * 1e-3)
    T = np.asarray(doc["registration"]["T_jig_body"])
    body = np.asarray(_scan().cloud["xyz"])
    np.testing.assert_allclose(p, body @ T[:3, :3].T + T[:3, 3], atol=1e-9)       # the points, in the jig frame
