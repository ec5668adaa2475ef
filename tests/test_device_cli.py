"""`ulscal device …` against `ulscal sim-device` in another process over a pty (one device for the
module), and against a pty nobody answers (exit 2, one line, within a short --timeout-s)."""

import json
import os
import tty

import cv2
import pytest

from ulscal.calib.calfile import read_calibration, write_calibration
from ulscal.cli.main import main
from ulscal.scanner.device import load_device
from ulscal.sim.device_process import start_sim_device, stop_sim_device
from ulscal.sim.synthetic import true_calibration

DEV = load_device("uls100")
SERIAL = "ULS100-SIM-0001"
#: Generous: the tests must not flake on a loaded machine (a reply comes in milliseconds).
LINK = ["--timeout-s", "5"]


@pytest.fixture(scope="module")
def port():
    proc, port = start_sim_device("--pty", "--source", "synthetic", "--no-pacing", "--motion-steps-per-s", "1e5")
    try:
        yield port
    finally:
        assert stop_sim_device(proc) == 0


@pytest.fixture(scope="module")
def cals(tmp_path_factory):
    d = tmp_path_factory.mktemp("cals")
    write_calibration(d / "cal.json", true_calibration(DEV))
    write_calibration(d / "other.json", true_calibration(DEV, serial_number="ULS100-SIM-0009"))
    return d


def run(capsys, *argv):
    rc = main(["device", *argv])
    out, err = capsys.readouterr()
    return rc, out, err


def one_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def info(capsys, port) -> dict:
    rc, out, _ = run(capsys, "info", "--port", port, *LINK, "--json")
    assert rc == 0
    return json.loads(out)


def status(capsys, port) -> dict:
    rc, out, _ = run(capsys, "status", "--port", port, *LINK, "--json")
    assert rc == 0
    return json.loads(out)


def test_info_and_status_as_text_and_json(port, capsys):
    doc = info(capsys, port)
    assert doc["device"]["serial_number"] == SERIAL and doc["device"]["protocol_version"].startswith("1.")
    assert doc["device"]["step_deg"] > 0 and len(doc["device"]["sector_steps"]) == 2
    assert {"exposure_us", "gain_db", "laser_power_pct", "threshold_dn"} <= set(doc["params"])
    rc, out, _ = run(capsys, "info", "--port", port, *LINK)
    assert rc == 0 and SERIAL in out and "752 × 582 px" in out and "motor step" in out
    st = status(capsys, port)
    assert st["serial_number"] == SERIAL and st["state"] in ("BOOT", "IDLE") and isinstance(st["error_flags"], list)
    rc, out, _ = run(capsys, "status", "--port", port, *LINK)
    assert rc == 0 and "state:" in out and "error flags:" in out


def test_laser_on_and_off(port, capsys):
    rc, out, _ = run(capsys, "laser", "on", "--port", port, *LINK)
    assert rc == 0 and "laser on" in out and status(capsys, port)["laser_on"] is True
    rc, out, _ = run(capsys, "laser", "off", "--port", port, *LINK)
    assert rc == 0 and "laser off" in out and status(capsys, port)["laser_on"] is False


def test_home_then_move_in_degrees_and_a_move_outside_the_sector_is_refused(port, capsys):
    rc, out, _ = run(capsys, "home", "--port", port, *LINK)
    assert rc == 0 and "homed" in out
    st = status(capsys, port)
    assert st["state"] == "IDLE" and "NOT_HOMED" not in st["error_flags"]
    step_deg = info(capsys, port)["device"]["step_deg"]
    for deg in (10.0, -5.5):
        rc, out, _ = run(capsys, "move", str(deg), "--port", port, *LINK)
        assert rc == 0, out
        assert status(capsys, port)["head_step"] == round(deg / step_deg)
    before = status(capsys, port)["head_step"]
    rc, out, err = run(capsys, "move", "170", "--port", port, *LINK)
    line = one_line(err)
    assert rc == 2 and "outside the sector" in line and "170" in line
    assert status(capsys, port)["head_step"] == before                  # nothing was sent


@pytest.mark.parametrize("param,value,field", [("exposure", "3000", "exposure_us"), ("threshold", "25", "threshold_dn"),
                                               ("gain", "6.5", "gain_db"), ("laser-power", "40", "laser_power_pct")])
def test_set_each_parameter(port, capsys, param, value, field):
    rc, out, _ = run(capsys, "set", param, value, "--port", port, *LINK)
    assert rc == 0 and param in out
    assert info(capsys, port)["params"][field] == pytest.approx(float(value))


def test_a_bad_value_is_refused_before_the_port_is_opened(capsys):
    for argv in (["set", "threshold", "0", "--port", "./no-such-tty"], ["move", "nan", "--port", "./no-such-tty"],
                 ["laser", "dim", "--port", "./no-such-tty"]):
        with pytest.raises(SystemExit) as e:
            main(["device", *argv])
        assert e.value.code == 2
        one_line(capsys.readouterr().err)


def test_grab_writes_the_frame_as_png(port, capsys, tmp_path):
    out = tmp_path / "frame.png"
    rc, said, _ = run(capsys, "grab", str(out), "--port", port, *LINK, "--laser", "on")
    assert rc == 0 and "752 × 582 px" in said
    img = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert img is not None and img.shape == (582, 752) and img.max() > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frame.png"]          # no temp file left


def test_calibration_upload_download_and_serial_checks(port, capsys, cals, tmp_path):
    got = tmp_path / "got.json"
    # (the module's device starts with no calibration stored, unless this test ran before)
    rc, out, err = run(capsys, "put-calibration", str(cals / "other.json"), "--port", port, *LINK)
    line = one_line(err)
    assert rc == 2 and "ULS100-SIM-0009" in line and SERIAL in line
    rc, out, _ = run(capsys, "put-calibration", str(cals / "cal.json"), "--port", port, *LINK)
    assert rc == 0 and SERIAL in out
    rc, out, _ = run(capsys, "get-calibration", str(got), "--port", port, *LINK)
    assert rc == 0 and got.read_bytes() == (cals / "cal.json").read_bytes()
    assert read_calibration(got, expect_serial=SERIAL).serial_number == SERIAL
    # a calibration of another device stored on it (not with ulscal device) is not written out
    from ulscal.protocol.client import ScannerClient

    with ScannerClient(port, timeout_s=5) as c:
        c.connect()
        c.upload_calibration((cals / "other.json").read_bytes())
    wrong = tmp_path / "wrong.json"
    rc, out, err = run(capsys, "get-calibration", str(wrong), "--port", port, *LINK)
    line = one_line(err)
    assert rc == 2 and "ULS100-SIM-0009" in line and not wrong.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["got.json"]
    rc, _, _ = run(capsys, "put-calibration", str(cals / "cal.json"), "--port", port, *LINK)
    assert rc == 0


SUBCOMMANDS = [["info"], ["info", "--json"], ["status"], ["status", "--json"], ["laser", "on"], ["laser", "off"],
               ["move", "3"], ["home"], ["grab", "{tmp}/x.png"], ["get-calibration", "{tmp}/c.json"],
               ["put-calibration", "{cal}"], ["set", "exposure", "1000"], ["set", "threshold", "9"],
               ["set", "gain", "1"], ["set", "laser-power", "10"]]


@pytest.fixture(scope="module")
def silent_port():
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    os.close(slave)
    try:
        yield path
    finally:
        os.close(master)


@pytest.mark.parametrize("argv", SUBCOMMANDS, ids=" ".join)
def test_a_port_nobody_answers_is_one_line_and_exit_2(argv, silent_port, cals, tmp_path, capsys):
    argv = [a.format(tmp=tmp_path, cal=cals / "cal.json") for a in argv]
    rc, out, err = run(capsys, *argv, "--port", silent_port, "--timeout-s", "0.2")
    line = one_line(err)
    assert rc == 2 and "no answer from" in line and "check cable, baud rate and address" in line
    assert list(tmp_path.iterdir()) == []


def test_port_sim_runs_the_emulator_in_process(capsys):
    sim = ["--port", "sim", "--sim-source", "synthetic", "--sim-motion-steps-per-s", "1e5", *LINK]
    rc, out, _ = run(capsys, "info", *sim, "--json")
    assert rc == 0 and json.loads(out)["device"]["serial_number"] == SERIAL
    rc, out, _ = run(capsys, "move", "-2", "--home", *sim)                  # a fresh emulator is not homed
    assert rc == 0 and "head at step" in out
