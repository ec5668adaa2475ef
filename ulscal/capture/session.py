"""Scan session: scanner client → raw capture file, with recovery and resume.

`run_scan` (or `ScanSession`) connects to the scanner (`ulscal.protocol.client.ScannerClient`),
checks that the calibration belongs to it (serial number, rows, step angle), plans the scan
from the calibration's head kinematics, and writes every profile once into an append-only
``.ulsraw`` (`ulscal.capture.rawfile.RawCaptureWriter`; its fsync policy: every record reaches
the kernel before the next is requested, and is fsynced every 64 records / 1 s by default —
``fsync="every"`` for one fsync per record).

Plan: the sector ``A:B`` degrees at ``S`` degrees per profile becomes motor steps through the
calibration (``head.zero_offset_deg``, ``stepper.step_deg``): first step ``s₀ = round((A − θ₀)/Δ)``,
``k = max(1, round(S/Δ))`` steps per profile, direction ``d = sign(B − A)``; profile ``i`` is the
frame at step ``s₀ + d·k·i`` approached in direction ``d``, for ``i = 0 … n − 1``. The capture
header records the plan (degrees) and the steps (``notes.scan_steps``).

Recovery, in PROTOCOL.md terms (§7, §11) — the capture ends holding **every planned index
exactly once**, each the profile of its step:

- a profile lost on the link is asked again with ``retransmit_profile`` at once, while the
  device holds it (`ulscal.protocol.client.ScanStream`);
- a profile the device no longer holds (NAK ``PROFILE_NOT_HELD``), or any index still missing
  after a scan ends, is **re-acquired**: ``set_params`` with ``sector_start_step`` /
  ``sector_end_step`` at the first and last step of the missing run, then
  ``start_scan(first_profile_index = first missing index)`` — the head scans just those steps
  again in the same direction and numbers them as the plan does (a single missing profile of a
  downward sweep is re-acquired with its neighbour, whose copy is dropped as a duplicate);
- a lost link (no answer after the retries, the port failing, a garbage flood, a device
  restart) is logged (``disconnect`` event), the port reopened and the device re-identified
  until ``reconnect_timeout_s``; then the device is brought back: a scan still running is
  stopped and its last profiles taken, a restarted device is homed, the missing profiles it
  still holds are retransmitted, and the rest re-acquired;
- a crash of the capture process (``kill -9``, power loss of the topside): run the same
  command with the same ``out`` again. `RawCaptureWriter.open` resumes the file (every complete
  record kept, a torn tail moved aside), the header must match (device, calibration, plan),
  and only the missing indices are requested — retransmitted while held, else re-acquired.

A profile that cannot be re-acquired after ``max_reacquire`` attempts is recorded (``gap``
event) and reported in `ScanResult.missing` — never silently.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from ulscal.errors import UlscalError

if TYPE_CHECKING:
    from collections.abc import Iterable

    from tqdm import tqdm as _Tqdm              # untyped (pyproject.toml): Any to mypy

    from ulscal.calib.calfile import Calibration
    from ulscal.capture.rawfile import RawCaptureWriter
    from ulscal.protocol.client import DeviceStatus, ScannerClient
    from ulscal.protocol.profile import ProfileRecord
    from ulscal.protocol.table import ErrorFlag
    from ulscal.scanner.kinematics import HeadKinematics

__all__ = ["ScanConfig", "ScanResult", "ScanSteps", "ScanSession", "run_scan", "plan_steps", "CaptureSetupError",
           "ScanAbortedError", "DeviceFaultError"]


class CaptureSetupError(UlscalError, ValueError):
    """The scan cannot start: the calibration does not fit the device, or the plan is invalid."""


class ScanAbortedError(UlscalError):
    """The scan stopped before it was complete (the link did not come back, the device failed).
    The capture file holds everything received and can be resumed with the same command."""


class DeviceFaultError(ScanAbortedError):
    """The device ended its scan with a fault (``scan_done`` FAULT / an ``error`` message).

    Attributes
    ----------
    error_flags : ulscal.protocol.ErrorFlag
    """

    def __init__(self, message: str, error_flags: ErrorFlag):
        super().__init__(message)
        self.error_flags = error_flags


@dataclass(frozen=True)
class ScanSteps:
    """The scan plan in motor steps (module docstring).

    Attributes
    ----------
    first_step : int
    step_size_steps : int
    direction : int
        +1 or −1.
    n_profiles : int
    motor_step_deg : float
        Head angle per motor step (degrees).
    """

    first_step: int
    step_size_steps: int
    direction: int
    n_profiles: int
    motor_step_deg: float

    def step_of(self, index: int) -> int:
        """Motor step of profile ``index``."""
        return self.first_step + self.direction * self.step_size_steps * int(index)

    @property
    def last_step(self) -> int:
        return self.step_of(self.n_profiles - 1)

    def to_dict(self) -> dict[str, Any]:
        return {"first_step": self.first_step, "step_size_steps": self.step_size_steps,
                "direction": self.direction, "n_profiles": self.n_profiles}


def _kinematics(cal: Calibration) -> HeadKinematics:
    from ulscal.scanner.kinematics import HeadKinematics

    d = cal.to_dict()
    if "head" not in d or "stepper" not in d:
        raise CaptureSetupError(f"calibration of {cal.serial_number} has no head/stepper section: it cannot place "
                                "profiles in the body frame; use a complete calibration file")
    h, st = d["head"], d["stepper"]
    return HeadKinematics(st["step_deg"], h["zero_offset_deg"], st["backlash_arcmin"] / 60.0,
                          np.asarray(h["axis_body"], dtype=float), np.asarray(h["axis_point_body_m"], dtype=float),
                          np.asarray(h["T_body_head0"], dtype=float), tuple(st["sector_deg"]))


def plan_steps(kin: HeadKinematics, start_deg: float, end_deg: float, step_deg: float) -> ScanSteps:
    """The scan plan in motor steps for a sector and an angle step (module docstring).

    Raises
    ------
    CaptureSetupError
        A step ≤ 0 or not finite.
    ulscal.scanner.kinematics.SectorError
        The sector leaves the mechanical sector.
    """
    for name, v in (("sector start", start_deg), ("sector end", end_deg), ("step", step_deg)):
        if not math.isfinite(v):
            raise CaptureSetupError(f"{name} must be a finite angle in degrees; got {v}")
    if not step_deg > 0:
        raise CaptureSetupError(f"--step-deg must be > 0; got {step_deg}")
    kin.check_in_sector([start_deg, end_deg])
    lo, hi = kin.sector_deg

    def inside(angle: float) -> int:    # nearest step, moved one step inward if it rounds out of the sector
        s = kin.step_for_angle(angle)
        nominal = s * kin.step_deg + kin.zero_offset_deg
        if nominal < lo - 1e-9:
            s += 1
        elif nominal > hi + 1e-9:
            s -= 1
        return s

    s0, s1 = inside(start_deg), inside(end_deg)
    k = max(1, int(round(step_deg / kin.step_deg)))
    d = 1 if s1 >= s0 else -1
    n = abs(s1 - s0) // k + 1
    return ScanSteps(int(s0), int(k), int(d), int(n), float(kin.step_deg))


#: Largest shift of a sector end, degrees, that `fit_plan_to_device` makes without asking: the
#: calibrated zero offset and the firmware's differ by a few motor steps at most.
DEVICE_SECTOR_TOLERANCE_DEG = 0.1


def fit_plan_to_device(steps: ScanSteps, sector_steps: tuple[int, int] | None) -> tuple[ScanSteps, int]:
    """The plan with its ends moved inward onto the device's mechanical sector, if it leaves it.

    The host plans with the calibration's zero offset, the device limits its head with the
    firmware's; at the ends of the mechanical sector the two can round to steps one apart (a
    ``--sector=-85:85`` plan ending at step 4699 on a device whose last step is 4698). A plan end
    outside the device's ``sector_min_step..sector_max_step`` (protocol 1.1 ``identify_reply``)
    by at most `DEVICE_SECTOR_TOLERANCE_DEG` moves onto the limit; the spacing stays the same.

    Parameters
    ----------
    steps : ScanSteps
        The plan from `plan_steps`.
    sector_steps : (int, int) or None
        The device's step limits; None (a protocol 1.0 device): the plan is returned unchanged.

    Returns
    -------
    (ScanSteps, int)
        The plan and how many motor steps its sector lost at the two ends together (0: unchanged).

    Raises
    ------
    CaptureSetupError
        A plan end outside the device's sector by more than the tolerance, or nothing left.
    """
    if sector_steps is None:
        return steps, 0
    lo, hi = (int(v) for v in sector_steps)
    a, b = steps.first_step, steps.last_step
    lim = max(1, int(math.floor(DEVICE_SECTOR_TOLERANCE_DEG / steps.motor_step_deg + 1e-9)))
    worst = max(lo - min(a, b), max(a, b) - hi, 0)
    if worst == 0:
        return steps, 0
    deg = steps.motor_step_deg
    if worst > lim or lo > hi:
        raise CaptureSetupError(
            f"the scan's motor steps {min(a, b)}..{max(a, b)} leave the device's mechanical sector {lo}..{hi} "
            f"by {worst} steps ({worst * deg:.3f}°): the calibration's zero offset does not fit this device's head "
            "(another device's calibration, or a head that needs re-calibration), or the sector is too wide; scan a "
            "narrower --sector")
    a2, b2 = min(max(a, lo), hi), min(max(b, lo), hi)
    n = abs(b2 - a2) // steps.step_size_steps + 1
    fitted = ScanSteps(a2, steps.step_size_steps, steps.direction, int(n), steps.motor_step_deg)
    return fitted, abs(a2 - a) + abs(b - fitted.last_step)


@dataclass(frozen=True)
class ScanConfig:
    """What to scan and where to write it (the ``ulscal scan`` options).

    Attributes
    ----------
    port : str
        Device path or pyserial URL (`ulscal.protocol.client.ScannerClient`).
    calibration : path
        The device's calibration file.
    out : path
        The ``.ulsraw`` capture (created, or resumed if it exists).
    sector_start_deg, sector_end_deg, step_deg : float
        Head angles of the first and last profile and between profiles, degrees.
    temperature_c, salinity_psu : float
        Water (recorded in the capture; the conversion uses them).
    baud, address, rs485, timeout_s
        Link settings (`ScannerClient`).
    fsync : {"every", "interval", "never"}
        Capture file durability (`ulscal.capture.rawfile`).
    exposure_us, threshold_dn, gain_db, laser_power_pct : optional
        Device parameters to set (default: the device's).
    reconnect_timeout_s : float
        How long to keep trying to re-establish a lost link.
    max_reacquire : int
        Re-acquisitions of one profile before it is given up (recorded as a gap).
    motion_timeout_s : float
        Longest a move or homing may take.
    notes : dict
        Free-form, recorded in the capture header.
    """

    port: str
    calibration: str | Path
    out: str | Path
    sector_start_deg: float
    sector_end_deg: float
    step_deg: float
    temperature_c: float = 10.0
    salinity_psu: float = 35.0
    baud: int = 115200
    address: int = 1
    rs485: bool = False
    timeout_s: float | None = None
    fsync: str = "interval"
    exposure_us: int | None = None
    threshold_dn: int | None = None
    gain_db: float | None = None
    laser_power_pct: int | None = None
    reconnect_timeout_s: float = 60.0
    max_reacquire: int = 3
    motion_timeout_s: float = 120.0
    notes: dict[str, Any] = field(default_factory=dict)


@dataclass
class ScanResult:
    """What a session did.

    Attributes
    ----------
    path : str
    n_planned, n_profiles : int
        Planned profiles and profiles in the capture.
    missing : list of int
        Planned indices not in the capture (empty when complete).
    complete : bool
    resumed : bool
        The session continued an existing capture.
    received : int
        Profiles written by this session.
    retransmitted, reacquired, lost_on_link : int
        Profiles recovered by retransmission, profiles re-acquired by rescanning, profiles the
        device no longer held when asked.
    disconnects : int
    duration_s, profiles_per_s : float
        Wall time of the session and its mean rate of new profiles.
    link_use : float
        Device→host bytes × 10 bits / baud / duration (fraction of the line).
    link_stats : dict
        `ulscal.protocol.client.LinkStats`.
    device : dict
        The device's identify reply.
    sector_trimmed_steps : int
        Motor steps the plan's ends moved inward onto the device's mechanical sector
        (`fit_plan_to_device`; 0: the plan as asked).
    """

    path: str
    n_planned: int
    n_profiles: int
    missing: list[int]
    complete: bool
    resumed: bool
    received: int = 0
    retransmitted: int = 0
    reacquired: int = 0
    lost_on_link: int = 0
    disconnects: int = 0
    duration_s: float = 0.0
    profiles_per_s: float = 0.0
    link_use: float = 0.0
    link_stats: dict[str, Any] = field(default_factory=dict)
    device: dict[str, Any] = field(default_factory=dict)
    sector_trimmed_steps: int = 0

    def to_dict(self) -> dict[str, Any]:
        from ulscal.io.files import to_plain

        d = dict(self.__dict__)
        d["missing"] = _ranges(self.missing)
        plain: dict[str, Any] = to_plain(d)
        return plain


def _ranges(idx: Iterable[int]) -> list[list[int]]:
    out: list[list[int]] = []
    for i in sorted(idx):
        if out and i == out[-1][1] + 1:
            out[-1][1] = i
        else:
            out.append([i, i])
    return out


def _runs(missing: Iterable[int]) -> list[tuple[int, int]]:
    return [(a, b) for a, b in _ranges(missing)]


class _Progress:
    """tqdm bar: profiles, profiles/s (tqdm's rate), link use (%), retransmitted and lost profiles;
    the postfix is refreshed at most 4× a second."""

    def __init__(self, enabled: bool, total: int, initial: int, baud: int, client: ScannerClient):
        self.client = client
        self.baud = baud
        self.bar: _Tqdm | None = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, unit="profile", desc="scanning", file=sys.stderr,
                            dynamic_ncols=True)
        self._t = time.monotonic()
        self._bytes = client.stats.bytes_rx
        self._use = 0.0

    def update(self, n: int = 1, force: bool = False) -> None:
        if self.bar is None:
            return
        self.bar.update(n)
        now = time.monotonic()
        dt = now - self._t
        if dt >= 0.25 or force:
            db = self.client.stats.bytes_rx - self._bytes
            a = min(1.0, dt)
            self._use = (1 - a) * self._use + a * (db * 10.0 / self.baud / dt)
            s = self.client.stats
            self.bar.set_postfix_str(f"link {100 * self._use:.0f} %, retransmitted {s.retransmitted}, "
                                     f"lost {s.lost_profiles}")
            self._t, self._bytes = now, self.client.stats.bytes_rx

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


_T = TypeVar("_T")


def _set_by_run(value: _T | None, what: str) -> _T:
    """``value``, which `ScanSession.run` sets before the methods that use it run."""
    if value is None:
        raise RuntimeError(f"ScanSession: no {what} yet (run() sets it up)")
    return value


class ScanSession:
    """One capture session (module docstring).

    Parameters
    ----------
    config : ScanConfig
    client : ScannerClient, optional
        Default: one for ``config.port``.
    progress : bool
        Progress bar on stderr.
    """

    def __init__(self, config: ScanConfig, *, client: ScannerClient | None = None, progress: bool = True) -> None:
        self.config = config
        self.client = client
        self.progress = bool(progress)
        self._trimmed = 0
        self.writer: RawCaptureWriter | None = None
        self.steps: ScanSteps | None = None
        self._bar: _Progress | None = None
        self._received = 0
        self._replays = 0
        self._reacquired = 0
        self._lost = 0
        self._disconnects = 0
        self._unexpected = 0
        self._reacquiring = False

    # What `run` sets before it calls any of the methods below that use them.
    @property
    def _client(self) -> ScannerClient:
        return _set_by_run(self.client, "client")

    @property
    def _writer(self) -> RawCaptureWriter:
        return _set_by_run(self.writer, "capture writer")

    @property
    def _steps(self) -> ScanSteps:
        return _set_by_run(self.steps, "scan plan")

    @property
    def _progress_bar(self) -> _Progress:
        return _set_by_run(self._bar, "progress bar")

    # ------------------------------------------------------------------ entry point
    def run(self) -> ScanResult:
        """Run the session to the end of the plan (or to a typed error; the capture is kept).

        Raises
        ------
        ulscal.calib.errors.SerialNumberMismatch
            The calibration belongs to another device (nothing is written).
        CaptureSetupError
            The calibration does not match the device (rows, step angle) or the plan is invalid.
        ulscal.capture.errors.HeaderMismatchError
            ``out`` exists and holds another scan.
        ulscal.protocol.client.PortOpenError, NoReplyError, GarbageFloodError, VersionMismatchError
            The device cannot be reached or speaks another protocol.
        ScanAbortedError
            The link was lost and did not come back within ``reconnect_timeout_s``, or the device
            faulted (`DeviceFaultError`).
        """
        from ulscal.calib.calfile import read_calibration
        from ulscal.calib.errors import SerialNumberMismatch
        from ulscal.capture.rawfile import CaptureHeader, RawCaptureWriter, ScanPlan
        from ulscal.protocol.client import ScannerClient

        cfg = self.config
        t0 = time.monotonic()
        cal = read_calibration(cfg.calibration)
        kin = _kinematics(cal)
        steps = plan_steps(kin, cfg.sector_start_deg, cfg.sector_end_deg, cfg.step_deg)
        self.steps = steps
        client = self.client or ScannerClient(cfg.port, baud=cfg.baud, address=cfg.address, rs485=cfg.rs485,
                                              timeout_s=cfg.timeout_s)
        self.client = client
        try:
            info = client.connect()
            if info.serial_number != cal.serial_number:
                raise SerialNumberMismatch(
                    f"{cfg.calibration}: this calibration belongs to device {cal.serial_number!r}, but the scanner at "
                    f"{cfg.port} is {info.serial_number!r} ({info.device_profile}): use the calibration file of "
                    f"{info.serial_number!r}")
            rows = cal.to_dict()["intrinsics"]["image_height_px"]
            if info.image_height_px != rows:
                raise CaptureSetupError(f"the device sends {info.image_height_px}-row profiles but the calibration "
                                        f"{cfg.calibration} is for a {rows}-row image")
            if abs(info.step_deg - steps.motor_step_deg) > 1e-6 * steps.motor_step_deg:
                raise CaptureSetupError(f"the device's motor step is {info.step_deg:.9g}°, the calibration's "
                                        f"{steps.motor_step_deg:.9g}°: wrong calibration or device configuration")
            steps, self._trimmed = fit_plan_to_device(steps, info.sector_steps)
            self.steps = steps
            d = steps.direction
            plan = ScanPlan(float(kin.angle_deg(steps.first_step, d)), float(kin.angle_deg(steps.last_step, d)),
                            steps.step_size_steps * steps.motor_step_deg, steps.n_profiles)
            notes = {"scan_steps": steps.to_dict(), "port": cfg.port,
                     **({"sector_trimmed_steps": self._trimmed} if self._trimmed else {}),
                     "device": {"firmware_version": info.firmware_version, "protocol": info.protocol_version},
                     **cfg.notes}
            header = CaptureHeader(info.serial_number, info.device_profile, cal.checksum, cfg.temperature_c,
                                   cfg.salinity_psu, plan, rows_per_profile=info.image_height_px, notes=notes)
            writer = RawCaptureWriter.open(cfg.out, header, fsync=cfg.fsync)
            self.writer = writer
        except BaseException:
            client.close()
            raise
        resumed = writer.resumed is not None
        try:
            have = writer.header.notes.get("scan_steps")
            if have is not None and have != steps.to_dict():
                fitted = ""
                if self._trimmed:
                    assert info.sector_steps is not None    # fit_plan_to_device trims only to the device's sector
                    fitted = (f" after fitting it to the device's mechanical sector {info.sector_steps[0]}.."
                              f"{info.sector_steps[1]} ({self._trimmed} steps trimmed)")
                raise CaptureSetupError(f"{cfg.out} was captured with the motor steps {have}, this plan gives "
                                        f"{steps.to_dict()}{fitted}: resume with the same calibration and sector "
                                        "(and device firmware), or capture into a new file")
            writer.add_event("session_start", "scan session started" + (" (resume)" if resumed else ""),
                             port=cfg.port, baud=cfg.baud, device=info.__dict__, n_present=writer.n_profiles,
                             n_planned=steps.n_profiles)
            self._bar = _Progress(self.progress, steps.n_profiles, writer.n_profiles, cfg.baud, client)
            if writer.missing():
                self._prepare()
                self._acquire()
            missing = writer.missing()
            stats = client.stats.as_dict()
            if missing:
                writer.add_event("gap", f"{len(missing)} planned profiles could not be acquired",
                                 ranges=_ranges(missing))
            writer.add_event("session_end", "scan session ended", received=self._received,
                             retransmitted=self._replays, reacquired=self._reacquired, lost_on_link=self._lost,
                             unexpected_profiles=self._unexpected, link=stats)
            writer.finish(message="scan complete" if not missing else f"{len(missing)} profiles missing")
        except BaseException as e:
            if not writer.closed:
                try:
                    writer.add_event("error", f"session stopped: {type(e).__name__}: {e}")
                except Exception:  # noqa: BLE001 - the file may be the failing part
                    pass
                writer.close()
            self._shutdown_device(stop=True)
            raise
        finally:
            if self._bar is not None:
                self._bar.close()
        self._shutdown_device()
        dt = time.monotonic() - t0
        return ScanResult(str(cfg.out), steps.n_profiles, steps.n_profiles - len(missing), missing, not missing,
                          resumed, self._received, self._replays, self._reacquired, self._lost, self._disconnects,
                          dt, self._received / dt if dt > 0 else 0.0,
                          client.stats.bytes_rx * 10.0 / cfg.baud / dt if dt > 0 else 0.0, stats, dict(info.__dict__),
                          self._trimmed)

    def _shutdown_device(self, *, stop: bool = False) -> None:
        """Laser off (and, after an error, stop a scan that may still run), then close the port.
        Best effort: a link that is gone cannot be told anything (the laser goes off at power-down)."""
        c = self._client
        for what in (("stop",) if stop else ()) + ("laser",):
            try:
                if not c.is_open:
                    break
                if what == "stop":
                    c.stop_scan()
                else:
                    c.laser(False)
            except Exception:  # noqa: BLE001 - best effort, see the docstring
                pass
        c.close()

    # ------------------------------------------------------------------ profiles
    def _offer(self, rec: ProfileRecord) -> bool:
        """Write one received profile if it is a missing planned one (validated against the plan)."""
        st = self._steps
        i = int(rec.index)
        w = self._writer
        if not 0 <= i < st.n_profiles or rec.step != st.step_of(i) or rec.direction != st.direction:
            self._unexpected += 1
            return False
        if i in w:
            return False
        w.append(rec)
        self._received += 1
        if self._reacquiring:
            self._reacquired += 1
        self._progress_bar.update(1)
        return True

    # ------------------------------------------------------------------ device states
    def _prepare(self) -> None:
        """Bring the device to IDLE, homed, laser on; take the missing profiles it still holds."""
        from ulscal.protocol.table import DeviceState, ErrorFlag

        c, cfg = self._client, self.config
        st = c.get_status()
        if st.state == DeviceState.SCANNING:
            for rec in c.stop_scan_and_collect(timeout_s=cfg.motion_timeout_s):
                if self._offer(rec):
                    self._replays += 1
            st = c.get_status()
        if st.state in (DeviceState.MOVING, DeviceState.HOMING, DeviceState.CAPTURING):
            st = c.wait_idle(timeout_s=cfg.motion_timeout_s)
        if st.state == DeviceState.BOOT or (st.error_flags & ErrorFlag.NOT_HOMED):
            if st.state == DeviceState.BOOT and self._writer.n_profiles:
                self._writer.add_event("device_restart", "the device is in BOOT (it restarted): homing it",
                                      error_flags=int(st.error_flags))
            c.home()
            st = c.wait_idle(timeout_s=cfg.motion_timeout_s)
        c.acknowledge_restart()
        self._take_held(st)
        c.laser(True)

    def _take_held(self, st: DeviceStatus) -> None:
        """Retransmit the missing profiles the device still holds (after a reconnect or a crash)."""
        from ulscal.protocol.client import ProfileNotHeldError

        if not st.held_count:
            return
        lo, hi = st.held_first_index, st.next_profile_index
        for i in self._writer.missing():
            if not lo <= i < hi:
                continue
            try:
                rec = self._client.retransmit_profile(i)
            except ProfileNotHeldError:
                continue
            if self._offer(rec):
                self._replays += 1

    # ------------------------------------------------------------------ acquisition
    def _acquire(self) -> None:
        from ulscal.protocol.client import (DeviceRestartedError, DeviceStalledError, GarbageFloodError, LinkLostError,
                                            NoReplyError)

        st, cfg, w = self._steps, self.config, self._writer
        attempts = np.zeros(st.n_profiles, dtype=np.int32)
        given_up: set[int] = set()
        first_pass = not self._writer.n_profiles
        while True:
            todo = [i for i in w.missing() if i not in given_up]
            if not todo:
                return
            a, b = _runs(todo)[0]
            if attempts[a] >= cfg.max_reacquire:
                given_up.update(range(a, b + 1))
                continue
            attempts[a:b + 1] += 1
            if a == b and st.direction < 0 and st.n_profiles > 1:
                a, b = (a - 1, b) if a > 0 else (a, b + 1)      # a one-step scan would be approached upward
            self._reacquiring = not first_pass
            try:
                self._scan_run(a, b)
            except (LinkLostError, NoReplyError, GarbageFloodError, DeviceRestartedError, DeviceStalledError) as e:
                self._recover(e)
            first_pass = False

    def _scan_run(self, a: int, b: int) -> None:
        """Scan the planned indices ``a … b`` (one ``start_scan``), writing what arrives."""
        from ulscal.protocol.client import DeviceErrorReport, NotHomedError, ProfileLost, ProfileReceived, ScanEnded
        from ulscal.protocol.table import ScanEnd

        c, st, cfg, w = self._client, self._steps, self.config, self._writer
        change: dict[str, int | float] = {"sector_start_step": st.step_of(a), "sector_end_step": st.step_of(b),
                  "step_size_steps": st.step_size_steps}
        for k in ("exposure_us", "threshold_dn", "gain_db", "laser_power_pct"):
            v = getattr(cfg, k)
            if v is not None:
                change[k] = v
        p = c.set_params(**change)
        if (p.sector_start_step, p.sector_end_step, p.step_size_steps) != \
                (change["sector_start_step"], change["sector_end_step"], change["step_size_steps"]):
            raise ScanAbortedError(f"the device applied the sector {p.sector_start_step}..{p.sector_end_step} step "
                                   f"{p.step_size_steps}, not the requested {change}")
        try:
            stream = c.scan_stream(a, b - a + 1)
        except NotHomedError:
            c.home()
            c.wait_idle(timeout_s=cfg.motion_timeout_s)
            stream = c.scan_stream(a, b - a + 1)
        lost: list[int] = []
        fault: DeviceErrorReport | None = None

        def log_lost() -> None:
            if lost:
                w.add_event("profile_lost", f"{len(lost)} profiles lost on the link and no longer held by the "
                                            "device: they will be re-acquired", ranges=_ranges(lost))
                lost.clear()

        try:
            for ev in stream:
                if isinstance(ev, ProfileReceived):
                    if self._offer(ev.record) and ev.replay:
                        self._replays += 1
                    if lost and not ev.replay:
                        log_lost()                      # one event per burst of losses
                elif isinstance(ev, ProfileLost):
                    lost.append(ev.index)
                    self._lost += 1
                elif isinstance(ev, DeviceErrorReport):
                    fault = ev
                    w.add_event("device_error", f"{ev.error_code.name}: {ev.detail}", error_flags=int(ev.error_flags))
                elif isinstance(ev, ScanEnded):
                    if ev.reason == ScanEnd.FAULT:
                        raise DeviceFaultError(
                            f"the device ended the scan with a fault (error flags {ev.error_flags!r}"
                            f"{'; ' + fault.detail if fault else ''}); the capture is kept: fix the device and run "
                            "the same command again to resume", ev.error_flags)
        finally:
            if not w.closed:
                log_lost()

    def _recover(self, err: Exception) -> None:
        """Re-establish a lost link (module docstring) or raise `ScanAbortedError`."""
        from ulscal.protocol.client import LinkError, PortOpenError, VersionMismatchError

        c, cfg, w = self._client, self.config, self._writer
        self._disconnects += 1
        w.add_event("disconnect", f"{type(err).__name__}: {err}", profiles=w.n_profiles)
        w.sync()
        deadline = time.monotonic() + cfg.reconnect_timeout_s
        last = err
        while True:
            try:
                info = c.reconnect()
                break
            except VersionMismatchError:
                raise
            except (LinkError, PortOpenError) as e:
                last = e
            if time.monotonic() >= deadline:
                raise ScanAbortedError(f"the link to {cfg.port} was lost ({err}) and did not come back within "
                                       f"{cfg.reconnect_timeout_s:.0f} s (last: {last}); the capture {cfg.out} holds "
                                       f"{w.n_profiles} of {self._steps.n_profiles} profiles: run the same command "
                                       "again to resume") from None
            time.sleep(0.5)
        if info.serial_number != w.header.serial_number:
            raise ScanAbortedError(f"after reconnecting, {cfg.port} is device {info.serial_number!r}, not "
                                   f"{w.header.serial_number!r}: the capture is kept")
        w.add_event("reconnect", f"link re-established ({c.baud} baud)", baud=c.baud)
        self._prepare()


def run_scan(config: ScanConfig, *, client: ScannerClient | None = None, progress: bool = True) -> ScanResult:
    """Run a scan session (`ScanSession`); see the module docstring."""
    return ScanSession(config, client=client, progress=progress).run()
