"""The station's records (`ulscal.calib.records`) and the displacement between two calibrations
(`ulscal.calib.compare`): history, drift plots and the re-calibration alert on 20 simulated
calibrations of one serial with a drift of fx; a diff of a calibration against itself is 0 mm;
two processes writing 100 records each at once leave 200 intact records; bad records files are
refused. The calibrations are the virtual scanner's true one with fx moved (no station is run)."""

from __future__ import annotations

import json
import math
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from ulscal.calib import records
from ulscal.calib.calfile import canonical_checksum, read_calibration, write_calibration
from ulscal.calib.compare import diff_calibrations
from ulscal.cli.main import main
from ulscal.scanner.device import load_device
from ulscal.sim.synthetic import true_calibration

ROOT = Path(__file__).resolve().parents[1]
#: fx of record k is fx0 + DRIFT_PX · k²: a slow drift whose step from one record to the next,
#: DRIFT_PX · (2k − 1), grows, so that the alert (against the previous record) fires from some k on.
DRIFT_PX = 0.0048
N_RECORDS = 20
ALERT_MM = 0.5


@pytest.fixture(scope="module")
def cal():
    return true_calibration(load_device("uls100"))


def _with(cal, **changes):
    doc = cal.to_dict()
    for key, value in changes.items():
        section, name = key.split("__")
        doc[section][name] = value
    return doc


def test_diff_of_a_calibration_against_itself_is_0_mm(cal, tmp_path, capsys):
    d = diff_calibrations(cal, cal)
    assert [r.range_m for r in d.ranges] == [0.5, 1.0, 2.0]
    assert all(r.n_points == 25 * 9 and r.n_lost == 0 for r in d.ranges)       # every row reaches every range
    assert d.max_mm == 0.0 and all(r.max_mm == 0.0 and r.rms_mm == 0.0 for r in d.ranges)
    write_calibration(tmp_path / "a.json", cal)
    assert main(["station", "diff", str(tmp_path / "a.json"), str(tmp_path / "a.json"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["max_mm"] == 0.0 and [r["max_mm"] for r in out["ranges"]] == [0.0, 0.0, 0.0]
    assert all(v == 0.0 for v in out["changes"].values())


def test_diff_of_a_head_zero_offset_change_is_the_rigid_rotation(cal):
    """A zero-offset change turns every point about the head axis by that angle, whatever the
    optics: the displacement is ρ Δθ, ρ the point's distance from the axis (a little more than
    its range: the camera sits off the axis)."""
    dtheta_deg = 0.01
    d = diff_calibrations(cal, _with(cal, head__zero_offset_deg=cal.doc["head"]["zero_offset_deg"] + dtheta_deg))
    for r in d.ranges:
        per_m = r.max_mm / (1e3 * math.radians(dtheta_deg))            # ρ of the farthest point, m
        assert r.range_m < per_m < r.range_m + 0.15, (r.range_m, per_m)
        assert r.rms_mm <= r.max_mm


def test_diff_grows_linearly_with_fx_and_in_cli_text(cal, tmp_path, capsys):
    fx = cal.doc["intrinsics"]["fx_px"]
    d1 = diff_calibrations(cal, _with(cal, intrinsics__fx_px=fx + 0.1))
    d2 = diff_calibrations(cal, _with(cal, intrinsics__fx_px=fx + 0.2))
    for a, b in zip(d1.ranges, d2.ranges):
        assert b.max_mm == pytest.approx(2 * a.max_mm, rel=0.01)
    write_calibration(tmp_path / "a.json", cal)
    write_calibration(tmp_path / "b.json", _with(cal, intrinsics__fx_px=fx + 0.1))
    assert main(["station", "diff", str(tmp_path / "a.json"), str(tmp_path / "b.json")]) == 0
    text = capsys.readouterr().out
    assert "fx_px +0.1" in text and f"{d1.ranges[2].max_mm:.4f}" in text


def _expected_first_alert(cal) -> tuple:
    """The first record whose step of fx moves points by more than ALERT_MM, from a finite-difference
    estimate of the displacement per px of fx (one diff of +h px), and the margins on both sides."""
    h = 0.05
    fx = cal.doc["intrinsics"]["fx_px"]
    mm_per_px = diff_calibrations(cal, _with(cal, intrinsics__fx_px=fx + h)).max_mm / h
    predicted = [mm_per_px * DRIFT_PX * (2 * k - 1) for k in range(1, N_RECORDS)]        # record k vs k − 1
    first = next(k for k, p in enumerate(predicted, start=1) if p > ALERT_MM)
    return first, predicted, mm_per_px


def test_history_of_20_calibrations_with_a_drift_of_fx(cal, tmp_path, capsys):
    db = tmp_path / "records.sqlite"
    fx0 = cal.doc["intrinsics"]["fx_px"]
    written = []
    for k in range(N_RECORDS):
        path = write_calibration(tmp_path / f"cal_{k:02d}.json", _with(cal, intrinsics__fx_px=fx0 + DRIFT_PX * k * k))
        written.append(path)
        rec = records.add_record(db, read_calibration(tmp_path / f"cal_{k:02d}.json"), note=f"week {k}",
                                 calibration_path=tmp_path / f"cal_{k:02d}.json", alert_mm=ALERT_MM,
                                 recorded_utc=f"2026-{1 + k // 10:02d}-{1 + 2 * (k % 10):02d}T09:00:00Z")
        assert rec.serial_number == cal.serial_number and rec.checksum == path.checksum
    first, predicted, mm_per_px = _expected_first_alert(cal)
    # the crossing is clear of the threshold on both sides (the estimate decides it)
    assert predicted[first - 2] < 0.97 * ALERT_MM < 1.03 * ALERT_MM < predicted[first - 1]

    hist = records.history(db, cal.serial_number)
    assert len(hist) == N_RECORDS
    assert [r.note for r in hist] == [f"week {k}" for k in range(N_RECORDS)]
    assert [r.figures["fx_px"] for r in hist] == pytest.approx([fx0 + DRIFT_PX * k * k for k in range(N_RECORDS)])
    assert [r.checksum for r in hist] == [c.checksum for c in written]
    assert hist[0].alert.previous_id is None and hist[0].alert.max_mm is None
    assert [r.alert.previous_id for r in hist[1:]] == [r.record_id for r in hist[:-1]]
    moved = [r.alert.max_mm for r in hist[1:]]
    assert all(b > a for a, b in zip(moved, moved[1:]))                           # monotone with the step
    assert moved == pytest.approx(predicted, rel=0.02)
    fired = [k for k, r in enumerate(hist) if r.alert.fired]
    assert fired == list(range(first, N_RECORDS)), (fired, first, moved)
    drift = [r.alert.drift_mm for r in hist[1:]]                                  # against the first record
    assert all(b > a for a, b in zip(drift, drift[1:]))
    assert drift[-1] == pytest.approx(diff_calibrations(written[0], written[-1]).max_mm)

    # the command: a table with one line per record, ALERT where it fired, and the drift plots
    png = tmp_path / "history.png"
    assert main(["station", "history", cal.serial_number, "--db", str(db), "--png", str(png)]) == 0
    lines = capsys.readouterr().out.splitlines()
    rows = [ln for ln in lines if "T09:00:00Z" in ln]
    assert len(rows) == N_RECORDS
    assert [k for k, ln in enumerate(rows) if " ALERT " in ln] == fired
    assert f"{N_RECORDS - first} re-calibration alerts (threshold {ALERT_MM:g} mm" in lines[-1]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image

    assert matplotlib.image.imread(png).shape[:2] == (1000, 1200)
    assert main(["station", "history", cal.serial_number, "--db", str(db), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert [r["alert"]["fired"] for r in doc["records"]] == [k in fired for k in range(N_RECORDS)]
    print(f"\nfx drift {DRIFT_PX} px·k²: {mm_per_px:.3f} mm per px of fx (largest, at 2 m); first alert at record "
          f"{first} ({moved[first - 2]:.3f} → {moved[first - 1]:.3f} mm, threshold {ALERT_MM} mm)")


WRITER = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from ulscal.calib.records import add_record
    from ulscal.scanner.device import load_device
    from ulscal.sim.synthetic import true_calibration

    db, who, n, go = sys.argv[1], sys.argv[2], int(sys.argv[3]), Path(sys.argv[4])
    cal = true_calibration(load_device("uls100")).to_dict()
    Path(go.parent / f"ready_{who}").touch()
    while not go.exists():
        time.sleep(0.001)
    for i in range(n):
        cal["intrinsics"]["fx_px"] = 420.0 + (0.5 if who == "B" else 0.0) + 1e-3 * i
        add_record(db, cal, note=f"{who} {i}", alert_mm=None, station=f"station {who}")
""")


def test_two_processes_writing_100_records_each_leave_200_intact_records(tmp_path):
    db, go = tmp_path / "shared.sqlite", tmp_path / "go"
    procs = [subprocess.Popen([sys.executable, "-c", WRITER, str(db), who, "100", str(go)], cwd=ROOT,
                              env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}, stderr=subprocess.PIPE, text=True)
             for who in ("A", "B")]
    t_end = time.monotonic() + 60
    while not all((tmp_path / f"ready_{w}").exists() for w in "AB") and time.monotonic() < t_end:
        time.sleep(0.01)
    go.touch()                                          # both start writing at once
    errs = [p.communicate(timeout=120)[1] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], errs
    con = sqlite3.connect(db)
    try:
        assert con.execute("PRAGMA integrity_check").fetchone() == ("ok",)
        rows = con.execute("SELECT id, note, station, checksum, previous_id, figures_json, calibration_json "
                           "FROM calibrations ORDER BY id").fetchall()
    finally:
        con.close()
    assert len(rows) == 200
    assert sorted(r[1] for r in rows) == sorted(f"{w} {i}" for w in "AB" for i in range(100))
    for rid, note, station, checksum, prev, figures, doc in rows:
        doc = json.loads(doc)
        assert canonical_checksum(doc) == checksum == doc["checksum"]["value"]          # each document intact
        who, i = note.split()
        assert station == f"station {who}"
        assert json.loads(figures)["fx_px"] == doc["intrinsics"]["fx_px"] == pytest.approx(
            420.0 + (0.5 if who == "B" else 0.0) + 1e-3 * int(i))
    # one serial: each record's previous is the one written just before it (the writes were serialised)
    ids = [r[0] for r in rows]
    assert [r[4] for r in rows] == [None, *ids[:-1]]
    # and they did run at once: the two writers' records interleave
    writers = [r[1][0] for r in rows]
    assert sum(a != b for a, b in zip(writers, writers[1:])) >= 2
    for w in "AB":                                       # each writer's records in its own order
        assert [int(r[1].split()[1]) for r in rows if r[1][0] == w] == list(range(100))
    assert len(records.history(db, "ULS100-SIM-0001")) == 200


def test_a_file_that_is_not_station_records_is_refused(cal, tmp_path):
    garbage = tmp_path / "garbage.sqlite"
    garbage.write_bytes(bytes(range(256)) * 8)
    other = tmp_path / "other.sqlite"
    con = sqlite3.connect(other)
    con.execute("CREATE TABLE t (x)")
    con.commit()
    con.close()
    empty = tmp_path / "empty.sqlite"
    empty.write_bytes(b"")
    for path, match in ((garbage, "not a station records file"), (other, "not station records")):
        before = path.read_bytes()
        with pytest.raises(records.StationRecordsError, match=match):
            records.check_records_db(path)
        with pytest.raises(records.StationRecordsError, match=match):
            records.add_record(path, cal, alert_mm=None)
        with pytest.raises(records.StationRecordsError, match=match):
            records.history(path, "X")
        assert path.read_bytes() == before
    with pytest.raises(records.StationRecordsError, match="an empty database"):
        records.history(empty, "X")
    with pytest.raises(records.StationRecordsError, match="no station records file"):
        records.history(tmp_path / "missing.sqlite", "X")
    assert not (tmp_path / "missing.sqlite").exists()
    records.check_records_db(empty)                      # an empty file takes the first record
    records.add_record(empty, cal, alert_mm=None)
    with pytest.raises(records.StationRecordsError, match=r"no calibration of serial 'X'.*ULS100-SIM-0001"):
        records.history(empty, "X")
    # a camera-only calibration is recorded, and not compared (no points to move)
    cam_only = {k: v for k, v in cal.to_dict().items() if k not in ("laser", "head")}
    rec = records.add_record(empty, cam_only, alert_mm=1.0)
    assert rec.alert.previous_id is not None and rec.alert.max_mm is None and not rec.alert.fired
    assert rec.figures["head_axis_body"] is None


def test_calibrate_station_refuses_a_bad_records_file_before_any_work(tmp_path, capsys):
    bad = tmp_path / "records.sqlite"
    bad.write_text("not a database\n")
    rc = main(["calibrate", "station", "--sim", "--images", str(tmp_path / "st"), "--out", str(tmp_path / "c.json"),
               "--db", str(bad), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "not a station records file" in err and len(err.strip().splitlines()) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["records.sqlite"]
    rc = main(["calibrate", "station", "--sim", "--images", str(tmp_path / "st"), "--out", str(tmp_path / "c.json"),
               "--db", str(tmp_path / "c.json"), "--no-progress"])
    assert rc == 2 and "--db" in capsys.readouterr().err


def test_the_default_records_file(monkeypatch, tmp_path):
    monkeypatch.setenv("ULSCAL_STATION_DB", str(tmp_path / "x.sqlite"))
    assert records.default_db_path() == tmp_path / "x.sqlite"
    monkeypatch.delenv("ULSCAL_STATION_DB")
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path))
    assert records.default_db_path() == tmp_path / "ulscal" / "station_records.sqlite"
    monkeypatch.delenv("XDG_DATA_HOME")
    assert records.default_db_path() == Path.home() / ".local" / "share" / "ulscal" / "station_records.sqlite"
    assert np.isfinite(records.DEFAULT_ALERT_MM)


def test_a_calibration_that_loses_every_point_fires_the_alert(cal, tmp_path):
    """The laser moved to the other side of the camera: B triangulates none of A's stripe pixels.
    No point moves (nothing to measure), but the alert must fire, and say why."""
    a = cal.to_dict()
    b = cal.to_dict()
    T = np.array(b["laser"]["T_head_laser"], dtype=float)
    T[0, 3] = -T[0, 3]
    b["laser"]["T_head_laser"] = T.tolist()
    d = diff_calibrations(a, b)
    assert d.n_lost > 0 and all(r.n_points == 0 for r in d.ranges), d
    db = tmp_path / "r.sqlite"
    records.add_record(db, a, alert_mm=3.0)
    rec = records.add_record(db, b, alert_mm=3.0)
    assert rec.alert.fired and rec.alert.max_mm == 0.0
    assert sum(r["n_lost"] for r in rec.alert.ranges) == d.n_lost
    same = records.add_record(db, b, alert_mm=3.0)          # the same calibration again: nothing lost, no alert
    assert not same.alert.fired and same.alert.max_mm == 0.0
