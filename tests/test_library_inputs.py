"""Every document the library reads — device profiles, jig models, calibration files, cloud
metadata, MSIS scenes, scan-folder manifests (JSON), pose and navigation files (CSV) — refuses a
hostile file with its own typed error naming the file (an `UlscalError`, never a RecursionError,
UnicodeDecodeError or csv.Error traceback), whether or not the command line checked it first; and
the emulator refuses a TCP port that does not exist with its own error."""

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


@pytest.mark.parametrize("reader", ["poses", "nav"])
def test_a_pose_or_navigation_file_with_a_huge_field_is_a_typed_error(tmp_path, reader):
    from ulscal.msis.dead_reckoning import read_nav_csv
    from ulscal.msis.poses import read_poses_csv

    p = tmp_path / "track.csv"
    p.write_text('time_s,x_m,y_m,theta_rad\n0,"' + "1" * 200_000 + '",0,0\n')       # beyond csv's field limit
    with pytest.raises(UlscalError, match=r"track\.csv.*CSV"):
        (read_poses_csv if reader == "poses" else read_nav_csv)(p)


def test_the_emulator_refuses_a_tcp_port_that_does_not_exist():
    from ulscal.sim.emulator import EmulatorError, TcpLink

    with pytest.raises(EmulatorError, match="65535"):
        TcpLink(port=99999)
    assert issubclass(EmulatorError, UlscalError)
