"""The header layer of a ``.ulsraw`` capture: the file preamble (magic, format version, CRC),
the scan plan (`ScanPlan`) and the header record's document (`CaptureHeader`, schema
``ulscal.rawcapture/1``), with their validation.

The format reference is the docstring of `ulscal.capture.rawfile`.
"""

from __future__ import annotations

import datetime
import math
import platform
import re
import socket
import struct
import zlib
from dataclasses import dataclass, field

import numpy as np

from ulscal import __version__
from ulscal.capture.errors import RawCaptureFormatError
from ulscal.io.files import to_plain

__all__ = ["MAGIC", "FORMAT_VERSION", "SCHEMA", "SUFFIX", "ScanPlan", "CaptureHeader"]

MAGIC = b"\x89ULSRAW\n"
FORMAT_VERSION = 1
SCHEMA = "ulscal.rawcapture/1"
SUFFIX = ".ulsraw"

_PREAMBLE = struct.Struct("<8sHHI")
_CRC = struct.Struct("<I")
_MAX_ROWS = 1 << 20
_HEX64 = re.compile(r"[0-9a-f]{64}")


def _utc_now(timespec: str = "seconds") -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec=timespec).replace("+00:00", "Z")


def _host_info() -> dict:
    return {"hostname": socket.gethostname(), "platform": platform.platform(),
            "python_version": platform.python_version()}


def _finite(v, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
        raise RawCaptureFormatError(f"{what} must be a finite number; got {v!r}")
    return float(v)


@dataclass(frozen=True)
class ScanPlan:
    """The scan the capture is meant to hold.

    Attributes
    ----------
    sector_start_deg, sector_end_deg : float
        Head angles of the first and last planned profile, degrees.
    step_deg : float
        Head angle between profiles, degrees (> 0).
    n_profiles : int
        Planned number of profiles; their indices are ``0 … n_profiles − 1``.
    """

    sector_start_deg: float
    sector_end_deg: float
    step_deg: float
    n_profiles: int

    def __post_init__(self):
        object.__setattr__(self, "sector_start_deg", _finite(self.sector_start_deg, "scan_plan.sector_start_deg"))
        object.__setattr__(self, "sector_end_deg", _finite(self.sector_end_deg, "scan_plan.sector_end_deg"))
        step = _finite(self.step_deg, "scan_plan.step_deg")
        if not step > 0:
            raise RawCaptureFormatError(f"scan_plan.step_deg must be > 0; got {step}")
        object.__setattr__(self, "step_deg", step)
        n = self.n_profiles
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise RawCaptureFormatError(f"scan_plan.n_profiles must be an integer ≥ 0; got {n!r}")
        object.__setattr__(self, "n_profiles", int(n))

    @classmethod
    def from_sector(cls, start_deg: float, end_deg: float, step_deg: float) -> "ScanPlan":
        """The plan of a sweep from ``start_deg`` to ``end_deg`` (inclusive) every ``step_deg``."""
        n = int(math.floor(abs(end_deg - start_deg) / step_deg + 1e-9)) + 1
        return cls(start_deg, end_deg, step_deg, n)

    def to_dict(self) -> dict:
        return {"sector_start_deg": self.sector_start_deg, "sector_end_deg": self.sector_end_deg,
                "step_deg": self.step_deg, "n_profiles": self.n_profiles}


_HEADER_KEYS = ("schema", "device", "calibration_checksum", "water", "scan_plan", "rows_per_profile", "software",
                "software_version", "started_utc", "host", "notes")


@dataclass(frozen=True)
class CaptureHeader:
    """The header record of a capture (schema ``ulscal.rawcapture/1``).

    Attributes
    ----------
    serial_number : str
        Serial number of the device that captured (non-empty).
    device_name : str or None
        Its device profile name (e.g. ``"uls100"``).
    calibration_checksum : str or None
        ``Calibration.checksum`` (64 lowercase hex digits, SHA-256) of the calibration file in
        use when capturing; None if none was known.
    temperature_c : float
        Water temperature, °C.
    salinity_psu : float
        Water salinity, PSU.
    plan : ScanPlan
    rows_per_profile : int or None
        Rows (sample lines) of every profile (the image height); None: not fixed.
    software_version : str
        ``ulscal.__version__`` of the writer.
    started_utc : str
        ISO 8601 UTC time the capture was created, ending in ``Z``.
    host : dict
        ``{"hostname", "platform", "python_version"}`` of the capturing computer.
    notes : dict
        Free-form JSON-able information (operator, site, …).
    """

    serial_number: str
    device_name: str | None
    calibration_checksum: str | None
    temperature_c: float
    salinity_psu: float
    plan: ScanPlan
    rows_per_profile: int | None = None
    software_version: str = __version__
    started_utc: str = field(default_factory=_utc_now)
    host: dict = field(default_factory=_host_info)
    notes: dict = field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.serial_number, str) or not self.serial_number.strip():
            raise RawCaptureFormatError(f"device.serial_number must be a non-empty string; got {self.serial_number!r}")
        if self.device_name is not None and not isinstance(self.device_name, str):
            raise RawCaptureFormatError(f"device.name must be a string or null; got {self.device_name!r}")
        c = self.calibration_checksum
        if c is not None and (not isinstance(c, str) or not _HEX64.fullmatch(c)):
            raise RawCaptureFormatError(f"calibration_checksum must be 64 lowercase hex digits or null; got {c!r}")
        object.__setattr__(self, "temperature_c", _finite(self.temperature_c, "water.temperature_c"))
        object.__setattr__(self, "salinity_psu", _finite(self.salinity_psu, "water.salinity_psu"))
        if not isinstance(self.plan, ScanPlan):
            raise RawCaptureFormatError(f"plan must be a ScanPlan; got {type(self.plan).__name__}")
        r = self.rows_per_profile
        if r is not None:
            if isinstance(r, bool) or not isinstance(r, (int, np.integer)) or not 0 < r <= _MAX_ROWS:
                raise RawCaptureFormatError(f"rows_per_profile must be an integer in 1..{_MAX_ROWS} or null; got {r!r}")
            object.__setattr__(self, "rows_per_profile", int(r))
        for name in ("software_version", "started_utc"):
            if not isinstance(getattr(self, name), str):
                raise RawCaptureFormatError(f"{name} must be a string; got {getattr(self, name)!r}")
        for name in ("host", "notes"):
            if not isinstance(getattr(self, name), dict):
                raise RawCaptureFormatError(f"{name} must be an object; got {getattr(self, name)!r}")

    def to_dict(self) -> dict:
        """The JSON document of the header record."""
        return {"schema": SCHEMA,
                "device": {"serial_number": self.serial_number, "name": self.device_name},
                "calibration_checksum": self.calibration_checksum,
                "water": {"temperature_c": self.temperature_c, "salinity_psu": self.salinity_psu},
                "scan_plan": self.plan.to_dict(),
                "rows_per_profile": self.rows_per_profile,
                "software": "ulscal", "software_version": self.software_version,
                "started_utc": self.started_utc,
                "host": to_plain(self.host), "notes": to_plain(self.notes)}

    @classmethod
    def from_dict(cls, d) -> "CaptureHeader":
        """Parse and validate a header document.

        Raises
        ------
        RawCaptureFormatError
            Another schema, a missing or unknown key, or a value of the wrong type.
        """
        if not isinstance(d, dict):
            raise RawCaptureFormatError(f"the header must be a JSON object; got {type(d).__name__}")
        if d.get("schema") != SCHEMA:
            raise RawCaptureFormatError(f"header schema is {d.get('schema')!r}; this ulscal reads {SCHEMA!r}")
        unknown = sorted(set(d) - set(_HEADER_KEYS))
        if unknown:
            raise RawCaptureFormatError(f"unknown header key(s) {unknown}; known: {list(_HEADER_KEYS)}")
        try:
            dev, water, plan = d["device"], d["water"], d["scan_plan"]
            return cls(serial_number=dev["serial_number"], device_name=dev.get("name"),
                       calibration_checksum=d["calibration_checksum"], temperature_c=water["temperature_c"],
                       salinity_psu=water["salinity_psu"],
                       plan=ScanPlan(plan["sector_start_deg"], plan["sector_end_deg"], plan["step_deg"],
                                     plan["n_profiles"]),
                       rows_per_profile=d.get("rows_per_profile"), software_version=d["software_version"],
                       started_utc=d["started_utc"], host=d.get("host", {}), notes=d.get("notes", {}))
        except KeyError as e:
            raise RawCaptureFormatError(f"header key {e.args[0]!r} is missing") from None
        except (TypeError, AttributeError) as e:
            raise RawCaptureFormatError(f"header has a value of the wrong type: {e}") from None

    def identity(self) -> dict:
        """The fields a resumed capture must share with its file (see `mismatches`)."""
        return {"device.serial_number": self.serial_number, "device.name": self.device_name,
                "calibration_checksum": self.calibration_checksum,
                **{f"scan_plan.{k}": v for k, v in self.plan.to_dict().items()},
                "rows_per_profile": self.rows_per_profile}

    def mismatches(self, other: "CaptureHeader") -> dict:
        """``{field: (self's value, other's value)}`` for every identity field that differs.

        Identity: device serial number and name, calibration checksum, scan plan, rows per
        profile. Water, times, host, software version and notes may differ between the sessions
        of one capture (a resume records the new session's values in its event)."""
        a, b = self.identity(), other.identity()
        return {k: (a[k], b[k]) for k in a if a[k] != b[k]}


def _preamble() -> bytes:
    h = struct.pack("<8sHH", MAGIC, FORMAT_VERSION, 0)
    return h + _CRC.pack(zlib.crc32(h))

