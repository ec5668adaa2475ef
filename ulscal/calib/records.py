"""The station's records: every calibration it wrote, per serial number, in one SQLite file.

A record is added after every station calibration that writes a calibration file
(``ulscal calibrate station``, PASS or FAIL): the serial number, the time (UTC), the operator's
note, the software version, the station (host), the calibration file's path and checksum, the
figures (`calibration_figures`: fx, fy, cx, cy, distortion, laser plane, head axis, zero
offset, backlash, RMS values …), the verdict, the whole calibration document, and the
comparison with the previous record of the same serial (`diff_calibrations` at 0.5, 1 and 2 m
over the field of view): the largest point displacement, and the **re-calibration alert** when it
exceeds the threshold (`DEFAULT_ALERT_MM` unless told). The displacement against the serial's
first record (``drift_mm``) is kept too: a slow drift moves little from one record to the next
and shows there.

The file (`default_db_path`, or ``--db FILE``) is standard-library ``sqlite3``. Two stations
may write one shared file at once: every write is one ``BEGIN IMMEDIATE`` transaction (the
previous record is read, compared and the new one inserted under one write lock, so two
writers never both take the same record as "previous"), with a busy timeout of
`BUSY_TIMEOUT_S`. The journal is the rollback journal (``journal_mode=DELETE``), not WAL: WAL
needs shared memory on one host, and a shared file may sit on a network drive. Reading
(`history`) opens the file read-only and never creates one.

Schema ``ulscal.station_records/1``: table ``meta(key, value)`` (``schema``), table
``calibrations`` (one row per record, columns as `StationRecord`; ``figures_json``,
``displacement_json`` and ``calibration_json`` hold JSON text).
"""

from __future__ import annotations

import datetime
import json
import os
import sqlite3
from dataclasses import asdict, dataclass
from pathlib import Path

from ulscal.errors import UlscalError

__all__ = ["RECORDS_SCHEMA", "DEFAULT_ALERT_MM", "BUSY_TIMEOUT_S", "DB_ENV", "StationRecordsError", "RecordAlert",
           "StationRecord", "default_db_path", "calibration_figures", "check_records_db", "add_record", "history",
           "serials", "record_calibration", "figure_changes", "drift_series", "plot_history"]

RECORDS_SCHEMA = "ulscal.station_records/1"
#: Default re-calibration alert threshold, mm: the largest point displacement at 0.5, 1 or 2 m against
#: the serial's previous record. Above the station's repeatability: two calibrations of one virtual
#: uls100 by independent simulated stations (21 rig stops) move points by 0.6–1.9 mm at 2 m (0.2–0.4 mm
#: at 0.5 and 1 m); with 3 rig stops 1.5–2.4 mm (docs/station_records.md).
DEFAULT_ALERT_MM = 3.0
#: How long a writer waits for another one's lock, s.
BUSY_TIMEOUT_S = 30.0
#: The environment variable that overrides the default file.
DB_ENV = "ULSCAL_STATION_DB"

_TABLES = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS calibrations (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    serial_number TEXT NOT NULL,
    recorded_utc TEXT NOT NULL,
    note TEXT,
    software_version TEXT NOT NULL,
    station TEXT NOT NULL,
    calibration_path TEXT,
    checksum TEXT NOT NULL,
    verdict TEXT,
    figures_json TEXT NOT NULL,
    previous_id INTEGER REFERENCES calibrations(id),
    first_id INTEGER REFERENCES calibrations(id),
    alert_threshold_mm REAL,
    displacement_max_mm REAL,
    displacement_json TEXT,
    drift_mm REAL,
    alert INTEGER,
    calibration_json TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS calibrations_by_serial ON calibrations (serial_number, id);
"""
_COLUMNS = ("id", "serial_number", "recorded_utc", "note", "software_version", "station", "calibration_path",
            "checksum", "verdict", "figures_json", "previous_id", "first_id", "alert_threshold_mm",
            "displacement_max_mm", "displacement_json", "drift_mm", "alert")


class StationRecordsError(UlscalError, ValueError):
    """The records file cannot be used: not a SQLite file, not a station records file, another
    schema, unreadable, or locked by another writer for longer than `BUSY_TIMEOUT_S`."""


@dataclass(frozen=True)
class RecordAlert:
    """A calibration compared with the previous record of its serial.

    Attributes
    ----------
    previous_id : int or None
        The record compared against (None: the serial's first record, nothing to compare).
    threshold_mm : float or None
        The alert threshold, mm (None: no comparison was asked for).
    max_mm : float or None
        Largest point displacement over every range, mm (None without a comparison).
    ranges : tuple of dict
        Per range: ``range_m``, ``n_points``, ``n_lost``, ``max_mm``, ``rms_mm``
        (`ulscal.calib.compare.RangeDisplacement`).
    drift_mm : float or None
        Largest point displacement against the serial's first record, mm.
    fired : bool
        ``max_mm > threshold_mm``, or the new calibration loses points the previous one
        triangulates (``n_lost`` of a range > 0: a change no displacement measures).
    """

    previous_id: int | None
    threshold_mm: float | None
    max_mm: float | None
    ranges: tuple = ()
    drift_mm: float | None = None
    fired: bool = False

    def to_dict(self) -> dict:
        d = asdict(self)
        d["ranges"] = [dict(r) for r in self.ranges]
        return d


@dataclass(frozen=True)
class StationRecord:
    """One calibration in the records (a row of table ``calibrations``).

    Attributes
    ----------
    record_id : int
        Row id, increasing in the order of writing (over every serial).
    serial_number : str
    recorded_utc : str
        ISO 8601, UTC, ends in ``Z``.
    note : str or None
        The operator's note.
    software_version : str
        The ulscal that wrote the calibration.
    station : str
        Host name of the station that recorded it.
    calibration_path : str or None
        The calibration file written (absolute path, as it was then).
    checksum : str
        The calibration's sha256 (`ulscal.calib.calfile.canonical_checksum`).
    verdict : str or None
        The calibration's verdict (``provenance.verdict``: PASS, WARN, FAIL), None if it has none.
    figures : dict
        `calibration_figures` of the calibration.
    alert : RecordAlert
    """

    record_id: int
    serial_number: str
    recorded_utc: str
    note: str | None
    software_version: str
    station: str
    calibration_path: str | None
    checksum: str
    verdict: str | None
    figures: dict
    alert: RecordAlert

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "alert"}
        d["alert"] = self.alert.to_dict()
        return d


def default_db_path() -> Path:
    """The station's records file: ``$ULSCAL_STATION_DB`` if set, else
    ``$XDG_DATA_HOME/ulscal/station_records.sqlite`` (``~/.local/share/ulscal/…`` without
    ``XDG_DATA_HOME``): one file per station computer and user account."""
    env = os.environ.get(DB_ENV, "").strip()
    if env:
        return Path(env)
    base = os.environ.get("XDG_DATA_HOME", "").strip() or os.path.join(os.path.expanduser("~"), ".local", "share")
    return Path(base) / "ulscal" / "station_records.sqlite"


# ----------------------------------------------------------------------------- figures
def _laser_plane_cam(doc: dict):
    """The laser plane in the camera frame ``(normal (3,), offset_m, rms_m or None, source)``: the
    calibrated ``laser_plane``, or the fan plane of the design ``laser`` pose."""
    import numpy as np

    lp = doc.get("laser_plane")
    if lp is not None:
        return [float(x) for x in lp["normal"]], float(lp["offset_m"]), lp.get("rms_m"), "laser_plane"
    if "laser" not in doc or "T_head_cam" not in doc:
        return None, None, None, None
    from ulscal.geometry.transforms import invert

    T = invert(np.asarray(doc["T_head_cam"]["matrix"], float)) @ np.asarray(doc["laser"]["T_head_laser"], float)
    n = T[:3, 1] * (1.0 if T[0, 1] >= 0 else -1.0)
    return n.tolist(), float(n @ T[:3, 3]), None, "laser.T_head_laser"


def calibration_figures(cal) -> dict:
    """The figures of a calibration that the records keep and plot.

    Parameters
    ----------
    cal : ulscal.calib.calfile.Calibration or dict

    Returns
    -------
    dict
        ``fx_px``, ``fy_px``, ``cx_px``, ``cy_px`` (px); ``model``, ``dist_names``, ``dist``;
        ``rms_px``, ``holdout_rms_px`` (px; intrinsics); ``laser_plane_normal_cam`` (unit 3-vector,
        camera frame), ``laser_plane_offset_m`` (m, plane n · p_cam = offset), ``laser_plane_rms_m``
        (m or None), ``laser_plane_source``; ``head_axis_body`` (unit 3-vector, body frame),
        ``head_axis_point_body_m`` (m), ``zero_offset_deg``, ``backlash_arcmin``;
        ``t_head_cam_m`` (the camera's origin in the head frame, m); and the station's own figures
        (``provenance.figures``: ``intrinsics_rms_px``, ``rig_pose_rms_px``, ``laser_plane_*`` …)
        under ``station``. Sections the calibration lacks give None.
    """
    doc = cal.doc if hasattr(cal, "doc") else cal
    i = doc["intrinsics"]
    n, d, rms, src = _laser_plane_cam(doc)
    h, st = doc.get("head"), doc.get("stepper")
    T = doc.get("T_head_cam")
    return {
        "fx_px": i["fx_px"], "fy_px": i["fy_px"], "cx_px": i["cx_px"], "cy_px": i["cy_px"],
        "model": i["model"], "dist_names": list(i["dist_names"]), "dist": list(i["dist"]),
        "rms_px": i.get("rms_px"), "holdout_rms_px": i.get("holdout_rms_px"),
        "laser_plane_normal_cam": n, "laser_plane_offset_m": d, "laser_plane_rms_m": rms, "laser_plane_source": src,
        "head_axis_body": list(h["axis_body"]) if h else None,
        "head_axis_point_body_m": list(h["axis_point_body_m"]) if h else None,
        "zero_offset_deg": h["zero_offset_deg"] if h else None,
        "backlash_arcmin": st["backlash_arcmin"] if st else None,
        "t_head_cam_m": [row[3] for row in T["matrix"][:3]] if T else None,
        "station": dict(doc.get("provenance", {}).get("figures") or {}),
    }


# ----------------------------------------------------------------------------- the file
def _utc_now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")


def _connect(path: Path, *, write: bool) -> sqlite3.Connection:
    """A connection in autocommit mode (transactions are explicit); read-only unless ``write``."""
    try:
        if write:
            conn = sqlite3.connect(str(path), timeout=BUSY_TIMEOUT_S, isolation_level=None)
        else:
            conn = sqlite3.connect(f"{Path(path).absolute().as_uri()}?mode=ro", uri=True, timeout=BUSY_TIMEOUT_S,
                                   isolation_level=None)
        conn.execute(f"PRAGMA busy_timeout = {int(BUSY_TIMEOUT_S * 1000)}")
    except sqlite3.Error as e:
        raise StationRecordsError(f"{path}: cannot open the station records: {e}") from None
    return conn


def _check_schema(conn: sqlite3.Connection, path, *, allow_empty: bool) -> bool:
    """True if the file holds the records' tables, False if it is an empty database (and
    ``allow_empty``); else `StationRecordsError`."""
    try:
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        if not tables and allow_empty:
            return False
        if not {"meta", "calibrations"} <= tables:
            raise StationRecordsError(f"{path}: a SQLite file, but not station records (tables: "
                                      f"{', '.join(sorted(tables)) or 'none'}); give another --db file")
        row = conn.execute("SELECT value FROM meta WHERE key = 'schema'").fetchone()
    except sqlite3.DatabaseError as e:
        raise StationRecordsError(f"{path}: not a station records file ({e}); give another --db file") from None
    if row is None or row[0] != RECORDS_SCHEMA:
        raise StationRecordsError(f"{path}: records of schema {row[0] if row else None!r}; this ulscal reads "
                                  f"{RECORDS_SCHEMA!r}")
    return True


def check_records_db(path) -> None:
    """Refuse, before any work, a records file that a station could not add to: an existing
    file that is not empty and is not station records of this schema (`StationRecordsError`).
    A missing or empty file is fine (the first record creates the tables); nothing is written."""
    p = Path(path)
    if not p.exists() or (p.is_file() and p.stat().st_size == 0):
        return
    if not p.is_file():
        raise StationRecordsError(f"{p}: not a file; give the station records file")
    conn = _connect(p, write=False)
    try:
        _check_schema(conn, p, allow_empty=True)
    finally:
        conn.close()


def _read(path, what: str):
    """A read-only connection to existing records (`StationRecordsError` otherwise)."""
    p = Path(path)
    if not p.is_file():
        raise StationRecordsError(f"{p}: no station records file (a station writes it with its first "
                                  f"`ulscal calibrate station`; give --db FILE or set {DB_ENV})")
    conn = _connect(p, write=False)
    try:
        if not _check_schema(conn, p, allow_empty=True):
            raise StationRecordsError(f"{p}: an empty database, no station records in it ({what})")
    except BaseException:
        conn.close()
        raise
    return conn


def _record_from_row(row) -> StationRecord:
    r = dict(zip(_COLUMNS, row))
    disp = json.loads(r["displacement_json"]) if r["displacement_json"] else []
    alert = RecordAlert(r["previous_id"], r["alert_threshold_mm"], r["displacement_max_mm"], tuple(disp),
                        r["drift_mm"], bool(r["alert"]))
    return StationRecord(r["id"], r["serial_number"], r["recorded_utc"], r["note"], r["software_version"],
                         r["station"], r["calibration_path"], r["checksum"], r["verdict"],
                         json.loads(r["figures_json"]), alert)


def history(path, serial_number: str) -> list[StationRecord]:
    """Every record of ``serial_number`` in the records file ``path``, oldest first.

    Raises
    ------
    StationRecordsError
        The file is missing, not station records, or has no record of that serial (the message
        lists the serials it has).
    """
    conn = _read(path, f"serial {serial_number!r}")
    try:
        rows = conn.execute(f"SELECT {', '.join(_COLUMNS)} FROM calibrations WHERE serial_number = ? ORDER BY id",
                            (str(serial_number),)).fetchall()
        if not rows:
            known = [r[0] for r in conn.execute("SELECT DISTINCT serial_number FROM calibrations ORDER BY 1")]
            shown = ", ".join(known[:20]) + (f", … ({len(known) - 20} more)" if len(known) > 20 else "")
            raise StationRecordsError(f"{path}: no calibration of serial {serial_number!r} recorded"
                                      f" (recorded: {shown or 'none'})")
        return [_record_from_row(r) for r in rows]
    except sqlite3.DatabaseError as e:
        raise StationRecordsError(f"{path}: cannot read the station records: {e}") from None
    finally:
        conn.close()


def serials(path) -> dict:
    """``{serial number: number of records}`` of the records file ``path``."""
    conn = _read(path, "no serial")
    try:
        return dict(conn.execute("SELECT serial_number, COUNT(*) FROM calibrations GROUP BY 1 ORDER BY 1").fetchall())
    except sqlite3.DatabaseError as e:
        raise StationRecordsError(f"{path}: cannot read the station records: {e}") from None
    finally:
        conn.close()


def record_calibration(path, record_id: int):
    """The calibration document (`ulscal.calib.calfile.Calibration`) stored with a record."""
    from ulscal.calib.calfile import Calibration

    conn = _read(path, f"record {record_id}")
    try:
        row = conn.execute("SELECT calibration_json FROM calibrations WHERE id = ?", (int(record_id),)).fetchone()
    except sqlite3.DatabaseError as e:
        raise StationRecordsError(f"{path}: cannot read the station records: {e}") from None
    finally:
        conn.close()
    if row is None:
        raise StationRecordsError(f"{path}: no record {record_id}")
    return Calibration(json.loads(row[0]))


def _as_checksummed(cal):
    """A `Calibration` with its checksum (validated and checksummed as `write_calibration` would)."""
    import copy

    from ulscal.calib.calfile import Calibration, canonical_checksum, validate_calibration

    doc = copy.deepcopy(cal.doc if isinstance(cal, Calibration) else cal)
    if not isinstance(doc.get("checksum"), dict):
        validate_calibration(doc, require_checksum=False)
        doc["checksum"] = {"algorithm": "sha256", "value": canonical_checksum(doc)}
    return Calibration(doc)


def add_record(path, cal, *, note: str | None = None, calibration_path=None, alert_mm: float | None = DEFAULT_ALERT_MM,
               recorded_utc: str | None = None, station: str | None = None, **diff_options) -> StationRecord:
    """Add a calibration to the records file ``path`` (created with its folder if missing).

    Parameters
    ----------
    path : path
        The records file.
    cal : ulscal.calib.calfile.Calibration or dict
        The calibration as written (its checksum is kept; one is computed if it has none).
    note : str, optional
        The operator's note.
    calibration_path : path, optional
        The calibration file written (kept as an absolute path).
    alert_mm : float or None
        Alert threshold, mm: the calibration is compared with the previous record of its serial
        and with the first one (`ulscal.calib.compare.diff_calibrations`); the alert fires when
        the largest displacement exceeds it. None: no comparison (faster; no alert).
    recorded_utc : str, optional
        The time of the record (ISO 8601 UTC ending in ``Z``; default now).
    station : str, optional
        The station's name (default: the host name).
    **diff_options
        Passed to `diff_calibrations` (``ranges_m``, ``n_rows``, ``n_head_angles``, water).

    Returns
    -------
    StationRecord
        The record as stored.

    Raises
    ------
    StationRecordsError
        The file is not station records, or stayed locked for `BUSY_TIMEOUT_S`.
    """
    import socket

    from ulscal import __version__

    cal = _as_checksummed(cal)
    p = Path(path)
    if alert_mm is not None and not (float(alert_mm) >= 0.0):
        raise StationRecordsError(f"alert_mm must be ≥ 0 mm; got {alert_mm!r}")
    check_records_db(p)
    p.parent.mkdir(parents=True, exist_ok=True)
    conn = _connect(p, write=True)
    try:
        conn.execute("PRAGMA journal_mode = DELETE")
        conn.execute("BEGIN IMMEDIATE")
        try:
            if not _check_schema(conn, p, allow_empty=True):
                for stmt in _TABLES.split(";"):          # one by one: executescript would commit
                    if stmt.strip():
                        conn.execute(stmt)
                conn.execute("INSERT OR IGNORE INTO meta (key, value) VALUES ('schema', ?)", (RECORDS_SCHEMA,))
            serial = cal.serial_number
            prev = conn.execute("SELECT id, calibration_json FROM calibrations WHERE serial_number = ? "
                                "ORDER BY id DESC LIMIT 1", (serial,)).fetchone()
            first = conn.execute("SELECT id, calibration_json FROM calibrations WHERE serial_number = ? "
                                 "ORDER BY id LIMIT 1", (serial,)).fetchone()
            alert = _compare(cal, prev, first, alert_mm, diff_options)
            figures = calibration_figures(cal)
            prov = cal.doc.get("provenance", {})
            row = (serial, recorded_utc or _utc_now(), note, str(prov.get("software_version") or __version__),
                   station or socket.gethostname(),
                   str(Path(calibration_path).absolute()) if calibration_path else None,
                   cal.checksum, prov.get("verdict"), json.dumps(figures, allow_nan=False),
                   alert.previous_id, first[0] if first else None, alert.threshold_mm, alert.max_mm,
                   json.dumps([dict(r) for r in alert.ranges], allow_nan=False) if alert.ranges else None,
                   alert.drift_mm, int(alert.fired), json.dumps(cal.doc, sort_keys=True, allow_nan=False))
            cur = conn.execute(f"INSERT INTO calibrations ({', '.join(_COLUMNS[1:])}, calibration_json) "
                               f"VALUES ({', '.join('?' * len(_COLUMNS))})", row)
            record_id = int(cur.lastrowid)
            conn.execute("COMMIT")
        except BaseException:
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            raise
        stored = conn.execute(f"SELECT {', '.join(_COLUMNS)} FROM calibrations WHERE id = ?", (record_id,)).fetchone()
    except sqlite3.DatabaseError as e:
        why = f" (another writer held it for more than {BUSY_TIMEOUT_S:g} s)" if "locked" in str(e) else ""
        raise StationRecordsError(f"{p}: cannot add the record: {e}{why}") from None
    finally:
        conn.close()
    return _record_from_row(stored)


def _compare(cal, prev, first, alert_mm, diff_options) -> RecordAlert:
    """The `RecordAlert` of ``cal`` against the previous and the first record (rows ``(id,
    calibration_json)`` or None). Calibrations that cannot be compared (one of them camera-only,
    images of different sizes, a geometry the comparison refuses) give no displacement and no
    alert; the record is kept all the same."""
    from ulscal.calib.calfile import Calibration
    from ulscal.calib.compare import SCANNER_SECTIONS, diff_calibrations

    def size(doc):
        return doc["intrinsics"]["image_width_px"], doc["intrinsics"]["image_height_px"]

    def moved(row):
        old = json.loads(row[1])
        if any(k not in d for d in (old, cal.doc) for k in SCANNER_SECTIONS) or size(old) != size(cal.doc):
            return None
        try:
            return diff_calibrations(Calibration(old), cal, **diff_options)
        except UlscalError:           # e.g. degenerate geometry in an old record: recorded, not compared
            return None

    if alert_mm is None:
        return RecordAlert(prev[0] if prev else None, None, None)
    if prev is None:
        return RecordAlert(None, float(alert_mm), None)
    d = moved(prev)
    if d is None:
        return RecordAlert(prev[0], float(alert_mm), None)
    drift = d if first[0] == prev[0] else moved(first)
    ranges = tuple(asdict(r) for r in d.ranges)
    return RecordAlert(prev[0], float(alert_mm), d.max_mm, ranges, None if drift is None else drift.max_mm,
                       d.max_mm > float(alert_mm) or d.n_lost > 0)


# ----------------------------------------------------------------------------- the plot
def _angle_deg(a, b) -> float:
    """Angle between two directions, sign ignored (a plane normal, an axis), degrees; NaN if one is None."""
    import numpy as np

    if a is None or b is None:
        return float("nan")
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), abs(float(a @ b)))))


def figure_changes(fig_a: dict, fig_b: dict) -> dict:
    """What changed from calibration A to B, in the figures' units (`calibration_figures` of each).

    Returns
    -------
    dict
        ``fx_px``, ``fy_px``, ``cx_px``, ``cy_px`` (B − A, px); ``laser_plane_angle_deg`` (between the
        normals, deg); ``laser_plane_offset_mm`` (|offset| B − A, mm); ``head_axis_angle_deg`` (deg);
        ``zero_offset_deg`` (B − A); ``backlash_arcmin`` (B − A). None where a figure is missing.
    """
    def delta(key):
        a, b = fig_a.get(key), fig_b.get(key)
        return None if a is None or b is None else b - a

    def angle(key):
        x = _angle_deg(fig_a.get(key), fig_b.get(key))
        return None if x != x else x

    offsets = [fig_a.get("laser_plane_offset_m"), fig_b.get("laser_plane_offset_m")]   # a normal's sign is free
    return {"fx_px": delta("fx_px"), "fy_px": delta("fy_px"), "cx_px": delta("cx_px"), "cy_px": delta("cy_px"),
            "laser_plane_angle_deg": angle("laser_plane_normal_cam"),
            "laser_plane_offset_mm": None if offsets.count(None) else 1e3 * (abs(offsets[1]) - abs(offsets[0])),
            "head_axis_angle_deg": angle("head_axis_body"), "zero_offset_deg": delta("zero_offset_deg"),
            "backlash_arcmin": delta("backlash_arcmin")}


def drift_series(records) -> dict:
    """Per-record series of the history plot and table (one value per record, oldest first).

    Returns
    -------
    dict
        ``time`` (datetime, UTC), ``fx_px``, ``cx_px``, ``plane_angle_deg`` (the laser plane's
        normal against the first record's, deg), ``plane_offset_mm`` (offset minus the first
        record's, mm), ``axis_angle_deg`` (head axis against the first record's, deg),
        ``zero_offset_deg``, ``displacement_mm`` (against the previous record; NaN where none),
        ``drift_mm`` (against the first), ``alert`` (bool).
    """
    nan = float("nan")
    f0 = records[0].figures
    out = {k: [] for k in ("time", "fx_px", "cx_px", "plane_angle_deg", "plane_offset_mm", "axis_angle_deg",
                           "zero_offset_deg", "displacement_mm", "drift_mm", "alert")}
    for r in records:
        f = r.figures
        out["time"].append(datetime.datetime.fromisoformat(r.recorded_utc.replace("Z", "+00:00")))
        out["fx_px"].append(f["fx_px"])
        out["cx_px"].append(f["cx_px"])
        out["plane_angle_deg"].append(_angle_deg(f["laser_plane_normal_cam"], f0["laser_plane_normal_cam"]))
        d, d0 = f["laser_plane_offset_m"], f0["laser_plane_offset_m"]
        out["plane_offset_mm"].append(nan if d is None or d0 is None else 1e3 * (abs(d) - abs(d0)))
        out["axis_angle_deg"].append(_angle_deg(f["head_axis_body"], f0["head_axis_body"]))
        out["zero_offset_deg"].append(nan if f["zero_offset_deg"] is None else f["zero_offset_deg"])
        out["displacement_mm"].append(nan if r.alert.max_mm is None else r.alert.max_mm)
        out["drift_mm"].append(nan if r.alert.drift_mm is None else r.alert.drift_mm)
        out["alert"].append(r.alert.fired)
    return out


def plot_history(records, path) -> Path:
    """Drift plots of one serial's records into a PNG (written atomically): fx and cx (px), the
    laser plane (normal angle and offset against the first record), the head axis (angle against
    the first record) and zero offset, and the point displacement against the previous record
    with the alert threshold (alerts marked)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from ulscal.io.files import atomic_output

    s = drift_series(records)
    t = s["time"]
    fig = plt.figure(figsize=(12, 10), layout="constrained")
    grid = fig.add_gridspec(4, 2)
    ax0 = fig.add_subplot(grid[0, 0])
    panels = [(ax0, "fx_px", "fx (px)"), (fig.add_subplot(grid[0, 1], sharex=ax0), "cx_px", "cx (px)"),
              (fig.add_subplot(grid[1, 0], sharex=ax0), "plane_angle_deg", "laser plane normal\nvs first (°)"),
              (fig.add_subplot(grid[1, 1], sharex=ax0), "plane_offset_mm", "laser plane offset\nvs first (mm)"),
              (fig.add_subplot(grid[2, 0], sharex=ax0), "axis_angle_deg", "head axis vs first (°)"),
              (fig.add_subplot(grid[2, 1], sharex=ax0), "zero_offset_deg", "head zero offset (°)")]
    for ax, key, label in panels:
        ax.plot(t, s[key], "o-", ms=3)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.tick_params(labelbottom=False)
    ax = fig.add_subplot(grid[3, :], sharex=ax0)
    ax.plot(t, s["displacement_mm"], "o-", ms=3, label="vs previous record")
    ax.plot(t, s["drift_mm"], "^:", ms=3, color="C2", label="vs first record")
    thr = [r.alert.threshold_mm for r in records if r.alert.threshold_mm is not None]
    if thr:
        ax.axhline(thr[-1], color="C3", lw=1, label=f"alert threshold {thr[-1]:g} mm")
    fired = np.array(s["alert"], bool)
    if fired.any():
        ax.plot([x for x, f in zip(t, fired) if f], np.array(s["displacement_mm"])[fired], "x", color="C3", ms=9,
                mew=2, label="re-calibration alert")
    ax.set_ylabel("largest point displacement\nat 0.5–2 m (mm)")
    ax.set_xlabel("recorded (UTC)")
    ax.legend(fontsize=8, loc="upper left")
    ax.grid(alpha=0.3)
    ax.tick_params(axis="x", rotation=30)
    fig.suptitle(f"Station records — {records[0].serial_number}: {len(records)} calibrations, "
                 f"{records[0].recorded_utc} … {records[-1].recorded_utc}, {int(fired.sum())} alert(s)")
    path = Path(path)
    with atomic_output(path) as fh:
        fig.savefig(fh, dpi=100, format="png")
    plt.close(fig)
    return path
