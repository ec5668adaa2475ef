"""The README's main job: `ulscal demo` runs every built stage and writes what it says."""

import json

from ulscal.cli.main import main


def test_demo_runs_and_writes_its_artefacts(tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out)]) == 0
    summary = json.loads((out / "demo.json").read_text())
    assert summary["round_trip_max_px"] < 1e-6
    for f in ("flatport_error.png", "scan_ground_truth.png", "virtual_scanner/rig/laser_on.png",
              "virtual_scanner/scan/manifest.json", "calibration/cal.json", "calibration/report/report.html"):
        assert (out / f).exists(), f
    assert summary["calibration"]["verdict"] == "PASS"
    assert abs(summary["calibration"]["errors_vs_truth"]["fx_rel"]) < 1e-3
    assert (out / "cloud.ply").exists() and summary["cloud"]["points"] > 1000
    assert summary["cloud"]["error_median_mm"] < 3.0
    assert summary["not_yet_built"], "the demo must say what is not built yet"
