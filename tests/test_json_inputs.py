"""Every JSON document the library reads — device profiles, jig models, calibration files, cloud
metadata, MSIS scenes, station descriptions, scan-folder manifests — refuses a hostile file with
its own typed error naming the file (an `UlscalError`, never a RecursionError or
UnicodeDecodeError traceback), whether or not the command line checked it first."""

from __future__ import annotations

import pytest

from ulscal.errors import UlscalError

BAD = {"deep": "[" * 100000 + "]" * 100000, "binary": b"\xff\xfe\x00garbage\x81", "list": "[1, 2]",
       "broken": '{"a": 1', "empty": ""}


def _write(tmp_path, kind, name="doc.json"):
    p = tmp_path / name
    data = BAD[kind]
    p.write_bytes(data if isinstance(data, bytes) else data.encode())
    return p


def _loaders():
    from ulscal.calib.calfile import read_calibration
    from ulscal.jigs.models import load_jig
    from ulscal.metrology.scan import load_meta
    from ulscal.scanner.device import load_device
    from ulscal.sim.msis import load_msis_scene

    return {"device": load_device, "jig": load_jig, "calibration": read_calibration, "meta": load_meta,
            "msis scene": load_msis_scene}


@pytest.mark.parametrize("kind", sorted(BAD))
@pytest.mark.parametrize("loader", ["device", "jig", "calibration", "meta", "msis scene"])
def test_a_hostile_json_file_is_a_typed_error_naming_it(tmp_path, loader, kind):
    p = _write(tmp_path, kind)
    with pytest.raises(UlscalError) as e:
        _loaders()[loader](p)
    assert str(p) in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("kind", sorted(BAD))
def test_a_scan_folder_with_a_hostile_manifest_is_refused_naming_it(tmp_path, kind):
    from ulscal.calib.calfile import write_calibration
    from ulscal.capture.convert import convert
    from ulscal.scanner.device import load_device
    from ulscal.sim.synthetic import true_calibration

    write_calibration(tmp_path / "cal.json", true_calibration(load_device("uls100")))
    scan = tmp_path / "scan"
    (scan / "frames").mkdir(parents=True)
    _write(scan, kind, "manifest.json")
    with pytest.raises(UlscalError, match="manifest.json"):
        convert(scan, tmp_path / "cal.json", tmp_path / "out.ply")
    assert not (tmp_path / "out.ply").exists()
