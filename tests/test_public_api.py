"""The public API of the root package (`ulscal.__all__`, docs/api.md): every name resolves to the
object of the module that defines it, ``import ulscal`` stays light (lazy imports), and a
script that uses only ``import ulscal`` runs the chain sim → scan → convert → report."""

from __future__ import annotations

import importlib
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import ulscal

ROOT = Path(__file__).resolve().parents[1]
LAZY = sorted(ulscal._LAZY.items())


def test_all_lists_the_lazy_table_and_the_root_names():
    assert set(ulscal.__all__) == {"__version__", "data_dir", *ulscal._LAZY}
    assert len(ulscal.__all__) == len(set(ulscal.__all__))
    assert set(ulscal.__all__) <= set(dir(ulscal))


@pytest.mark.parametrize("name,target", LAZY, ids=[n for n, _ in LAZY])
def test_every_public_name_is_the_object_of_its_module(name, target):
    module_name, attr = target
    assert module_name.startswith("ulscal.")
    obj = getattr(ulscal, name)
    assert obj is getattr(importlib.import_module(module_name), attr)
    assert getattr(ulscal, name) is obj                        # cached, still the same


def test_an_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no_such_name"):
        ulscal.no_such_name  # noqa: B018
    assert not hasattr(ulscal, "no_such_name")


def test_import_ulscal_imports_nothing_heavy():
    code = textwrap.dedent("""
        import sys
        import ulscal
        heavy = [m for m in ("numpy", "open3d", "cv2", "scipy", "matplotlib", "serial") if m in sys.modules]
        sub = sorted(m for m in sys.modules if m.startswith("ulscal."))
        assert not heavy and not sub, (heavy, sub)
        dir(ulscal); ulscal.__all__; ulscal.__version__                      # still light
        assert "numpy" not in sys.modules and not [m for m in sys.modules if m.startswith("ulscal.")]
        ulscal.read_calibration                                             # the first use imports
        assert "ulscal.calib.calfile" in sys.modules
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 0, r.stderr


CHAIN = """
from pathlib import Path

import ulscal

work = Path("work")
work.mkdir()
dev = ulscal.load_device("uls100")
cal = work / "cal.json"
ulscal.write_calibration(cal, ulscal.true_calibration(dev))
assert ulscal.read_calibration(cal).checksum

# sim: the firmware emulator renders the near boss plate of the test jig
em = ulscal.build_emulator(device="uls100", scene="test_jig", source="rendered", seed=0, temperature_c=10.0,
                           salinity_psu=35.0, water_type="clear", baud=921600)
em.start()
cfg = ulscal.ScanConfig(port=em.port, calibration=cal, out=work / "capture.ulsraw", sector_start_deg=-57.0,
                        sector_end_deg=-30.0, step_deg=0.5, temperature_c=10.0, salinity_psu=35.0, baud=921600)
try:
    res = ulscal.run_scan(cfg, progress=False)
finally:
    em.stop()
assert res.complete
s = ulscal.summarize(work / "capture.ulsraw")
assert s.n_profiles == res.n_profiles and not list(s.missing)
assert ulscal.read_header(work / "capture.ulsraw").serial_number == dev.serial_number

# convert
conv = ulscal.convert(work / "capture.ulsraw", cal, work / "cloud.ply", progress=False)
cloud = ulscal.read_cloud(work / "cloud.ply")
assert cloud["xyz"].shape[0] == conv["n_points"] > 10_000

# report
rep = ulscal.run_report(work / "cloud.ply", ulscal.load_jig("test_jig"), work / "report")
feats = {f["name"]: f for f in rep["features"]}
for name in ("L_near_H1", "L_near_H3", "L_near_V1", "L_near_V2"):
    f = feats[name]
    assert f["measured_mm"] is not None and abs(f["deviation_mm"]) < 1.0, (name, f)
assert (work / "report" / "report.html").is_file()
print("verdict", rep["verdict"])
"""


def test_a_script_with_only_import_ulscal_runs_sim_convert_report(tmp_path):
    """The chain of docs/api.md on a small scan (27° of the near plate at 0.5°; ≈ 15 s)."""
    assert "from ulscal" not in CHAIN and "import ulscal." not in CHAIN
    (tmp_path / "chain.py").write_text(CHAIN)
    r = subprocess.run([sys.executable, "chain.py"], capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "verdict" in r.stdout


def test_the_sonar_side_through_the_public_api():
    """Simulate two turns of the pool, image them, find the corners, make a likelihood field (≈ 2 s)."""
    sim = ulscal.simulate_msis(ulscal.load_msis_scene("pool"), "micron", revolutions=2, seed=0)
    beams = sim.beams
    assert isinstance(beams, ulscal.Beams)
    revs = ulscal.split_revolutions(beams)
    assert list(revs.kind) == ["full", "full"]
    assert type(ulscal.cartesian_image(beams)).__name__ == "AcousticImage"
    run = ulscal.run_corners(beams)
    assert len(run.scans) == 2 and all(s.corners.xy_m.shape[0] > 0 for s in run.scans)
    assert isinstance(ulscal.acoustic_field(beams), ulscal.LikelihoodField)
