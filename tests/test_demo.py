"""The README's main job: `ulscal demo` runs the whole chain and writes what it says.

Run here with a coarse jig scan and a short station (the full demo takes a few minutes): every
stage runs and writes its artefacts; the figures of the full demo are in the closing notes."""

import json

from ulscal.cli.main import main


def test_demo_runs_the_whole_chain_and_writes_its_artefacts(tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--rig-stops", "2", "--boards", "10", "--step-deg", "2.5"]) == 0
    summary = json.loads((out / "demo.json").read_text())
    assert summary["round_trip_max_px"] < 1e-6
    for f in ("flatport_error.png", "calibration/cal.json", "calibration/report/report.html", "capture.ulsraw",
              "cloud.ply", "cloud.ply.meta.json", "scan_cloud.png", "report/report.html", "report/report.json"):
        assert (out / f).exists(), f
    assert summary["calibration"]["verdict"] == "PASS"
    assert abs(summary["calibration"]["errors_vs_truth"]["fx_rel"]) < 1e-3
    assert summary["scan"]["complete"] and summary["scan"]["n_profiles"] == summary["scan"]["n_planned"] > 40
    assert summary["cloud"]["points"] > 5000 and summary["cloud"]["error_median_mm"] < 3.0
    report = json.loads((out / "report" / "report.json").read_text())
    assert report["header"]["device_serial"] == json.loads((out / "cloud.ply.meta.json").read_text())["device_serial"]
    assert any(f["name"] == "PS" for f in report["features"])
