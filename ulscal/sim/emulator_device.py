"""The device model of the firmware emulator (`ulscal.sim.emulator`): the scanner head's state
machine as ``firmware_protocol/PROTOCOL.md`` describes it.

`DeviceModel` holds the power-up state (BOOT, not homed, BROWNOUT after a power cut), the
parameters and their validation, the head motion model (moves, homing and the take-up before a
scan at the head's speed), the command handlers of every message of the table, the reply
encoding (sequence numbers, SYNC, the retry cache), the baud-rate fallback, the profile stream
(its producer thread over the profile source, the hold buffer, ``scan_done``) and the virtual
clock of the profile timestamps. It is the base of `ulscal.sim.emulator.EmulatedScanner`, which
carries the frames over a link (`ulscal.sim.emulator_link`) through the injected faults
(`ulscal.sim.emulator_faults`) and provides the hooks `_enqueue`, `_wake` and `_profile_fault`.
`SUPPORTED_BAUDS` is importable from `ulscal.sim.emulator` as well.
"""

from __future__ import annotations

import queue
import threading
import time
import zlib
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ulscal.protocol.compress import decode_profile, encode_profile
from ulscal.protocol.framing import BadFrame, BadFrameKind
from ulscal.protocol.messages import Message, encode_message
from ulscal.protocol.table import (BROADCAST_ADDRESS, DEVICE_ADDRESS_MAX, DEVICE_ADDRESS_MIN, HOST_ADDRESS,
                                   PROTOCOL_MAJOR, PROTOCOL_MINOR, TABLE, DeviceState, ErrorCode, ErrorFlag,
                                   FrameFlag, ScanEnd, message_spec)

__all__ = ["DeviceModel", "SUPPORTED_BAUDS"]

SUPPORTED_BAUDS = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600)
_BAUD_FALLBACK_S = float(TABLE.timing["baud_fallback_s"])
_CLOCK_EPOCH_US = 1_000_000
_CLOCK_US_PER_STEP = 40_000


@dataclass
class _Scan:
    """The scan in progress: its steps, the profiles sent and the producer thread's queue."""

    first: int
    steps: np.ndarray
    direction: int
    sent: int = 0                   # profile frames completed (or in progress)
    produced: int = 0
    stop: bool = False
    done_queued: bool = False
    reason: int = int(ScanEnd.COMPLETE)
    cancel: threading.Event = field(default_factory=threading.Event)
    q: queue.Queue | None = None
    thread: threading.Thread | None = None
    t_next: float = 0.0             # earliest time of the next profile (motion, frame rate)
    error: str | None = None


class DeviceModel:
    """The device's state and its answers to the host (module docstring); the base of
    `ulscal.sim.emulator.EmulatedScanner`.

    The subclass sets ``source`` (a `ulscal.sim.emulator_sources.ProfileSource`), ``config``
    (an `ulscal.sim.emulator.EmulatorConfig`), ``serial_number`` and ``stats`` before the first
    `_power_on`, and provides the hooks `_enqueue`, `_wake` and `_profile_fault`.
    """

    stats: dict[str, Any]                   # counters, and "commands": {name: count}
    stored_calibration: bytes | None

    # ------------------------------------------------------------------ hooks
    def _enqueue(self, wire: bytes) -> None:
        """Queue a reply's wire bytes for transmission."""
        raise NotImplementedError

    def _wake(self) -> None:
        """Wake the device's main loop (from another thread)."""
        raise NotImplementedError

    def _profile_fault(self, index: int, now: float) -> bool:
        """Apply the faults due as the scan reaches profile ``index``; True: the device lost
        power (the profile is not sent)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ power
    def _power_on(self, *, first: bool) -> None:
        c, s = self.config, self.source
        self.state = DeviceState.BOOT
        self.homed = False
        self.head_step = int(c.boot_step)
        self.last_direction = 1
        self.laser_on = False
        self.error_flags = ErrorFlag.NOT_HOMED | (ErrorFlag(0) if first else ErrorFlag.BROWNOUT)
        self.address = int(c.address)
        self.baud = int(c.baud)
        self._baud_fallback = None
        lo, hi = s.sector_steps
        self.params = {"address": self.address, "baud": self.baud, "sector_start_step": lo, "sector_end_step": hi,
                       "step_size_steps": 5, "exposure_us": int(round(s.default_exposure_us() / 10.0) * 10),
                       "gain_db": 0.0, "laser_power_pct": 100, "threshold_dn": 10}
        self.tx_seq = 0
        self.sync_next = True
        self.cache = None                       # (cmd seq, cmd id, reply name, fields, reply seq, flags)
        self.held: OrderedDict = OrderedDict()  # index -> profile blob
        self.scan: _Scan | None = None
        self.next_profile_index = 0
        self._motion_end = None
        self._motion_target = None
        self._image = None
        self._image_id = 0
        self._staging: dict = {}
        self._boot_t = time.monotonic()
        self._pending_address = None

    # ------------------------------------------------------------------ timers: the head's motion, the baud fallback
    def _advance(self, now: float) -> None:
        if self._motion_end is not None and now >= self._motion_end:
            self._motion_end = None
            if self.state == DeviceState.HOMING:
                self.head_step = 0
                self.homed = True
                self.error_flags &= ~ErrorFlag.NOT_HOMED
            elif self._motion_target is not None:
                self.head_step = self._motion_target
            if self.state in (DeviceState.MOVING, DeviceState.HOMING):
                self.state = DeviceState.IDLE
        if self._baud_fallback is not None and now >= self._baud_fallback[1]:
            self.baud = self._baud_fallback[0]
            self.params["baud"] = self.baud
            self._baud_fallback = None

    # ------------------------------------------------------------------ replies
    def _encode(self, name: str, fields: dict, flags: int = 0, seq: int | None = None) -> tuple:
        if seq is None:
            seq = self.tx_seq
            self.tx_seq = (self.tx_seq + 1) % 65536
            if self.sync_next:
                flags |= int(FrameFlag.SYNC)
                self.sync_next = False
        return seq, flags, encode_message(name, fields, seq=seq, src=self.address, dst=HOST_ADDRESS, flags=flags)

    def _queue_reply(self, cmd_seq: int, cmd_id: int, name: str, fields: dict, flags: int = 0,
                     cache: bool = True) -> None:
        seq, flags, wire = self._encode(name, fields, flags)
        if cache:
            self.cache = (cmd_seq, cmd_id, name, fields, seq, flags)
        self._enqueue(wire)

    # ------------------------------------------------------------------ the profile stream
    def _stream_frame(self, now: float) -> tuple[bytes, str] | None:
        """The scan's next frame: a profile, ``scan_done`` or a source error (None: nothing now)."""
        sc = self.scan
        if sc is None or self.state != DeviceState.SCANNING:
            return None
        if (sc.stop or sc.sent >= sc.steps.size or sc.error) and not sc.done_queued:
            return self._finish_scan()
        if sc.stop or now < sc.t_next:
            return None
        try:
            item = sc.q.get_nowait()
        except queue.Empty:
            return None
        if isinstance(item, BaseException):
            sc.error = f"{type(item).__name__}: {item}"
            return self._send_error(item)
        k, rec = item
        index = sc.first + k
        if self._profile_fault(index, now):
            return None
        return self._profile_frame(sc, index, rec, now)

    def _profile_frame(self, sc: _Scan, index: int, rec, now: float) -> tuple:
        """The profile frame of scan profile ``index`` (held for retransmission; the head moves on)."""
        rec = replace(rec, index=index, timestamp_us=self._timestamp_us(rec.step, rec.direction))
        blob = encode_profile(rec)
        if self.config.max_held_profiles:
            self.held.pop(index, None)
            self.held[index] = blob
            while len(self.held) > self.config.max_held_profiles:
                self.held.popitem(last=False)
        sc.sent += 1
        self.next_profile_index = sc.first + sc.sent
        self.head_step = int(rec.step)
        self.last_direction = int(rec.direction)
        self.stats["profiles_sent"] += 1
        gap = abs(int(self.params["step_size_steps"])) / self._speed()
        if self.config.frame_rate_hz:
            gap = max(gap, 1.0 / self.config.frame_rate_hz)
        sc.t_next = now + gap
        _, _, wire = self._encode("profile", {"profile": rec})
        return wire, "profile"

    def _send_error(self, exc) -> tuple:
        self.error_flags |= ErrorFlag.SENSOR_FAULT
        _, _, wire = self._encode("error", {"error_code": int(ErrorCode.HARDWARE_FAULT),
                                            "error_flags": int(self.error_flags),
                                            "detail": f"profile source failed: {exc}"[:200]})
        return wire, "error"

    def _finish_scan(self) -> tuple:
        sc = self.scan
        sc.done_queued = True
        reason = ScanEnd.FAULT if sc.error else (ScanEnd.STOPPED if sc.stop and sc.sent < sc.steps.size
                                                 else ScanEnd.COMPLETE)
        self._stop_producer()
        self.state = DeviceState.IDLE
        _, _, wire = self._encode("scan_done", {"first_profile_index": sc.first, "n_profiles": sc.sent,
                                                "reason": int(reason), "error_flags": int(self.error_flags)})
        self.scan = None
        return wire, "scan_done"

    def _timestamp_us(self, step: int, direction: int) -> int:
        if self.config.clock == "real":
            return int((time.monotonic() - self._boot_t) * 1e6)
        lo, hi = self.source.sector_steps
        origin = lo if direction > 0 else hi
        return _CLOCK_EPOCH_US + _CLOCK_US_PER_STEP * abs(int(step) - origin)

    # ------------------------------------------------------------------ frames received
    def _bad_frame(self, b: BadFrame) -> None:
        self.stats["rx_bad_frames"] += 1
        self.error_flags |= ErrorFlag.RX_ERRORS
        fr = b.frame
        if fr is None or fr.dst != self.address or fr.src != HOST_ADDRESS:
            return                                  # never answer a frame whose header cannot be trusted
        if b.kind is BadFrameKind.BAD_VERSION:
            if fr.msg_id == message_spec("identify").msg_id:
                self._queue_reply(fr.seq, fr.msg_id, "identify_reply", self._identify_fields(fr.seq), cache=False)
            else:
                self._nak(fr.seq, fr.msg_id, ErrorCode.VERSION_MISMATCH,
                          f"this device speaks protocol {PROTOCOL_MAJOR}.{PROTOCOL_MINOR}, the frame "
                          f"{fr.version >> 4}.{fr.version & 15}")
        elif b.kind is BadFrameKind.UNKNOWN_MESSAGE:
            self._nak(fr.seq, fr.msg_id, ErrorCode.UNKNOWN_MESSAGE, f"message id 0x{fr.msg_id:02X} is not a command")
        elif b.kind is BadFrameKind.BAD_BODY:
            self._nak(fr.seq, fr.msg_id, ErrorCode.BAD_BODY, b.detail[:200])

    def _nak(self, seq: int, msg_id: int, code: ErrorCode, detail: str) -> None:
        self.stats["naks"] += 1
        self._queue_reply(seq, msg_id, "nak", {"request_seq": seq, "request_id": msg_id, "error_code": int(code),
                                                "detail": detail[:255]})

    def _identify_fields(self, seq: int) -> dict:
        s = self.source
        return {"request_seq": seq, "protocol_major": PROTOCOL_MAJOR, "protocol_minor": PROTOCOL_MINOR,
                "serial_number": self.serial_number, "firmware_version": self.config.firmware_version,
                "device_profile": s.device_name, "image_width_px": s.width_px,
                "image_height_px": s.n_rows, "step_deg": float(s.step_deg),
                "max_held_profiles": int(self.config.max_held_profiles),
                "max_chunk_bytes": int(self.config.max_chunk_bytes),
                "sector_min_step": int(s.sector_steps[0]), "sector_max_step": int(s.sector_steps[1])}

    def _speed(self) -> float:
        return float(self.config.motion_steps_per_s or self.source.max_steps_per_s)

    def _command(self, m: Message) -> None:
        if self._baud_fallback is not None:
            self._baud_fallback = None               # a valid frame at the new rate
        spec = message_spec(m.msg_id)
        if not spec.from_host:
            return
        broadcast = m.dst == BROADCAST_ADDRESS
        if broadcast:
            if spec.broadcast:
                self._execute(m, reply=False)
            return
        if m.flags & FrameFlag.SYNC:
            self.cache = None                        # a new host session: nothing of it was executed yet
        elif (m.flags & FrameFlag.RETRY) and self.cache is not None and self.cache[:2] == (m.seq, m.msg_id):
            _, _, name, fields, seq, flags = self.cache
            self.stats["retries_from_cache"] += 1
            _, _, wire = self._encode(name, fields, flags | int(FrameFlag.RETRY), seq=seq)
            self._enqueue(wire)
            return
        self._execute(m, reply=True)

    def _execute(self, m: Message, *, reply: bool) -> None:
        name = m.name
        cmds = self.stats["commands"]
        cmds[name] = cmds.get(name, 0) + 1
        spec = message_spec(name)
        seq, mid = m.seq, m.msg_id

        def nak(code, detail):
            if reply:
                self._nak(seq, mid, code, detail)

        def ack():
            if reply:
                self._queue_reply(seq, mid, "ack", {"request_seq": seq, "request_id": mid})

        if self.state == DeviceState.SCANNING and not spec.while_scanning:
            return nak(ErrorCode.BUSY, f"{name} is not accepted while scanning (stop_scan first)")
        handler = getattr(self, f"_cmd_{name}")
        handler(m, seq, mid, reply, ack, nak)

    # ------------------------------------------------------------------ commands
    def _cmd_identify(self, m, seq, mid, reply, ack, nak):
        self._queue_reply(seq, mid, "identify_reply", self._identify_fields(seq))

    def _params_reply(self, seq, mid):
        self._queue_reply(seq, mid, "params", {"request_seq": seq, **self.params})

    def _cmd_get_params(self, m, seq, mid, reply, ack, nak):
        self._params_reply(seq, mid)

    def _cmd_set_params(self, m, seq, mid, reply, ack, nak):
        p = dict(m.fields)
        p.pop("request_seq", None)
        lo, hi = self.source.sector_steps
        if self.state in (DeviceState.MOVING, DeviceState.HOMING, DeviceState.CAPTURING):
            return nak(ErrorCode.BUSY, f"set_params while {self.state.name}")
        checks = [("address", DEVICE_ADDRESS_MIN <= p["address"] <= DEVICE_ADDRESS_MAX,
                   f"{DEVICE_ADDRESS_MIN}..{DEVICE_ADDRESS_MAX}"),
                  ("baud", p["baud"] in SUPPORTED_BAUDS, f"one of {SUPPORTED_BAUDS}"),
                  ("sector_start_step", lo <= p["sector_start_step"] <= hi, f"the mechanical sector {lo}..{hi}"),
                  ("sector_end_step", lo <= p["sector_end_step"] <= hi, f"the mechanical sector {lo}..{hi}"),
                  ("step_size_steps", p["step_size_steps"] >= 1, "≥ 1"),
                  ("exposure_us", 10 <= p["exposure_us"] <= 1_000_000, "10..1000000 µs"),
                  ("gain_db", 0.0 <= p["gain_db"] <= 24.0, "0..24 dB"),
                  ("laser_power_pct", 0 <= p["laser_power_pct"] <= 100, "0..100 %"),
                  ("threshold_dn", 1 <= p["threshold_dn"] <= self.source.max_dn, f"1..{self.source.max_dn} DN")]
        for key, ok, rng in checks:
            if not ok:
                return nak(ErrorCode.BAD_VALUE, f"{key} = {p[key]} is outside {rng}")
        p["exposure_us"] = int(round(p["exposure_us"] / 10.0) * 10)     # the sensor clock: 10 µs
        old_baud = self.baud
        self.params = p
        self._params_reply(seq, mid)
        if p["baud"] != old_baud:
            self.baud = p["baud"]
            self._baud_fallback = (old_baud, time.monotonic() + _BAUD_FALLBACK_S)
        if p["address"] != self.address:
            self._pending_address = p["address"]

    def _cmd_laser(self, m, seq, mid, reply, ack, nak):
        self.laser_on = bool(m["on"])
        ack()

    def _cmd_move_to_step(self, m, seq, mid, reply, ack, nak):
        lo, hi = self.source.sector_steps
        if self.state in (DeviceState.MOVING, DeviceState.HOMING, DeviceState.CAPTURING):
            return nak(ErrorCode.BUSY, f"the head is {self.state.name}")
        if not self.homed:
            return nak(ErrorCode.NOT_HOMED, "home the head first")
        target = int(m["step"])
        if not lo <= target <= hi:
            return nak(ErrorCode.BAD_VALUE, f"step = {target} is outside the mechanical sector {lo}..{hi}")
        ack()
        self.last_direction = 1 if target >= self.head_step else -1
        self._start_motion(DeviceState.MOVING, target)

    def _start_motion(self, state, target) -> None:
        self.state = state
        self._motion_target = target
        self._motion_end = time.monotonic() + abs(target - self.head_step) / self._speed()

    def _cmd_home(self, m, seq, mid, reply, ack, nak):
        if self.state in (DeviceState.MOVING, DeviceState.HOMING, DeviceState.CAPTURING):
            return nak(ErrorCode.BUSY, f"the head is {self.state.name}")
        ack()
        self.last_direction = 1 if self.head_step <= 0 else -1
        self._start_motion(DeviceState.HOMING, 0)

    def _cmd_start_scan(self, m, seq, mid, reply, ack, nak):
        if self.state in (DeviceState.MOVING, DeviceState.HOMING, DeviceState.CAPTURING):
            return nak(ErrorCode.BUSY, f"the head is {self.state.name}")
        if not self.homed:
            return nak(ErrorCode.NOT_HOMED, "home the head before scanning")
        p = self.params
        a, b, inc = p["sector_start_step"], p["sector_end_step"], p["step_size_steps"]
        d = 1 if b >= a else -1
        steps = np.arange(a, b + d, d * inc, dtype=np.int64)
        ack()
        first = int(m["first_profile_index"])
        sc = _Scan(first, steps, d)
        # take-up: back off and approach the first step in the scan direction
        take_up = abs(self.head_step - (a - d * 20)) + 20
        sc.t_next = time.monotonic() + take_up / self._speed()
        self.scan = sc
        self.state = DeviceState.SCANNING
        self.next_profile_index = first
        self.stats["scans"] += 1
        self._start_producer(sc)

    def _cmd_stop_scan(self, m, seq, mid, reply, ack, nak):
        ack()
        if self.scan is not None and self.state == DeviceState.SCANNING:
            self.scan.stop = True
            self._stop_producer()
            self._wake()

    def _cmd_get_status(self, m, seq, mid, reply, ack, nak):
        held = self.held
        flags = self.error_flags
        self._queue_reply(seq, mid, "status", {
            "request_seq": seq, "state": int(self.state), "head_step": int(self.head_step),
            "temperature_c": 21.5 + 0.01 * (self.stats["profiles_sent"] % 100), "error_flags": int(flags),
            "laser_on": self.laser_on, "next_profile_index": int(self.next_profile_index),
            "held_first_index": int(min(held)) if held else 0, "held_count": len(held)})
        self.error_flags = ErrorFlag.NOT_HOMED if not self.homed else ErrorFlag(0)    # latched flags cleared

    def _cmd_capture_image(self, m, seq, mid, reply, ack, nak):
        if self.state in (DeviceState.MOVING, DeviceState.HOMING):
            return nak(ErrorCode.BUSY, f"the head is {self.state.name}")
        exp = int(m["exposure_us"]) or int(self.params["exposure_us"])
        p = self.params
        img = self.source.image(self.head_step, self.last_direction, laser_on=bool(m["laser_on"]), exposure_us=exp,
                                gain_db=p["gain_db"], laser_power_pct=p["laser_power_pct"])
        img = np.ascontiguousarray(img)
        bpp = 2 if img.dtype.itemsize == 2 else 1
        data = img.astype("<u2" if bpp == 2 else np.uint8).tobytes()
        cb = self.config.max_chunk_bytes
        self._image_id = (self._image_id + 1) % 65536
        self._image = (self._image_id, data, cb)
        H, W = img.shape
        self._queue_reply(seq, mid, "image_info", {
            "request_seq": seq, "image_id": self._image_id, "width_px": W, "height_px": H, "bytes_per_pixel": bpp,
            "chunk_bytes": cb, "n_chunks": -(-len(data) // cb), "image_crc32": zlib.crc32(data),
            "step": int(self.head_step), "direction": int(self.last_direction),
            "timestamp_us": self._timestamp_us(self.head_step, self.last_direction), "exposure_us": float(exp),
            "laser_on": bool(m["laser_on"])})

    def _cmd_get_image_chunk(self, m, seq, mid, reply, ack, nak):
        if self._image is None or m["image_id"] != self._image[0]:
            return nak(ErrorCode.BAD_CHUNK, f"image_id {m['image_id']} is not the held image "
                                            f"({self._image[0] if self._image else 'none'})")
        iid, data, cb = self._image
        n = -(-len(data) // cb)
        k = int(m["chunk"])
        if not 0 <= k < n:
            return nak(ErrorCode.BAD_CHUNK, f"chunk {k} is outside 0..{n - 1}")
        self._queue_reply(seq, mid, "image_chunk", {"request_seq": seq, "image_id": iid, "chunk": k, "n_chunks": n,
                                                    "data": data[k * cb:(k + 1) * cb]})

    def _cmd_cal_write(self, m, seq, mid, reply, ack, nak):
        k, n, total, data = int(m["chunk"]), int(m["n_chunks"]), int(m["total_bytes"]), m["data"]
        cb = self.config.max_chunk_bytes
        if n < 1 or not 0 <= k < n or total > n * cb or total <= (n - 1) * cb:
            return nak(ErrorCode.BAD_CHUNK, f"chunk {k} of {n} for {total} bytes does not fit {cb}-byte chunks")
        want = cb if k < n - 1 else total - (n - 1) * cb
        if len(data) != want:
            return nak(ErrorCode.BAD_CHUNK, f"chunk {k} has {len(data)} bytes; {want} expected")
        if k == 0 or self._staging.get("n") != n or self._staging.get("total") != total:
            self._staging = {"n": n, "total": total, "chunks": {}}
        self._staging["chunks"][k] = bytes(data)
        ack()

    def _cmd_cal_commit(self, m, seq, mid, reply, ack, nak):
        st = self._staging
        total, crc = int(m["total_bytes"]), int(m["crc32"])
        if not st or len(st["chunks"]) != st["n"] or st["total"] != total:
            have = len(st.get("chunks", {})) if st else 0
            return nak(ErrorCode.BAD_CHUNK, f"staging holds {have} of {st.get('n', 0) if st else 0} chunks for "
                                            f"{st.get('total', 0) if st else 0} bytes; commit asked for {total}")
        data = b"".join(st["chunks"][k] for k in range(st["n"]))
        if zlib.crc32(data) != crc:
            return nak(ErrorCode.CAL_CRC_MISMATCH, f"CRC-32 of the staged file is 0x{zlib.crc32(data):08x}, "
                                                   f"not 0x{crc:08x}")
        self.stored_calibration = data
        self._staging = {}
        ack()

    def _cmd_cal_read_info(self, m, seq, mid, reply, ack, nak):
        data = self.stored_calibration
        if data is None:
            return nak(ErrorCode.NO_CALIBRATION, "no calibration file is stored")
        cb = self.config.max_chunk_bytes
        self._queue_reply(seq, mid, "cal_info", {"request_seq": seq, "total_bytes": len(data),
                                                 "crc32": zlib.crc32(data), "chunk_bytes": cb,
                                                 "n_chunks": max(1, -(-len(data) // cb))})

    def _cmd_cal_read(self, m, seq, mid, reply, ack, nak):
        data = self.stored_calibration
        if data is None:
            return nak(ErrorCode.NO_CALIBRATION, "no calibration file is stored")
        cb = self.config.max_chunk_bytes
        n = max(1, -(-len(data) // cb))
        k = int(m["chunk"])
        if not 0 <= k < n:
            return nak(ErrorCode.BAD_CHUNK, f"chunk {k} is outside 0..{n - 1}")
        self._queue_reply(seq, mid, "cal_chunk", {"request_seq": seq, "chunk": k, "n_chunks": n,
                                                  "data": data[k * cb:(k + 1) * cb]})

    def _cmd_retransmit_profile(self, m, seq, mid, reply, ack, nak):
        idx = int(m["profile_index"])
        blob = self.held.get(idx)
        if blob is None:
            held = self.held
            rng = f"{min(held)}..{max(held)} ({len(held)} profiles)" if held else "none"
            return nak(ErrorCode.PROFILE_NOT_HELD, f"profile {idx} is not held; held: {rng}")
        self.stats["replays"] += 1
        self._queue_reply(seq, mid, "profile", {"profile": decode_profile(blob)}, flags=int(FrameFlag.REPLAY))

    # ------------------------------------------------------------------ the profile producer
    def _start_producer(self, sc: _Scan) -> None:
        sc.q = queue.Queue(maxsize=max(1, int(self.config.prefetch)))
        p = dict(self.params)
        laser = self.laser_on
        src = self.source

        def work():
            line = src.profiles(sc.steps, sc.direction, exposure_us=float(p["exposure_us"]),
                                threshold_dn=float(p["threshold_dn"]), gain_db=float(p["gain_db"]),
                                laser_power_pct=int(p["laser_power_pct"]), laser_on=laser)
            try:
                for k in range(sc.steps.size):
                    if sc.cancel.is_set():
                        return
                    rec = next(line)
                    while not sc.cancel.is_set():
                        try:
                            sc.q.put((k, rec), timeout=0.2)
                            break
                        except queue.Full:
                            continue
                    self._wake()
            except Exception as e:  # noqa: BLE001 - reported to the host as a device fault
                sc.q.put(e)
                self._wake()
            finally:
                line.close()

        sc.thread = threading.Thread(target=work, name="ulscal-emulator-source", daemon=True)
        sc.thread.start()

    def _stop_producer(self) -> None:
        sc = self.scan
        if sc is not None and sc.thread is not None:
            sc.cancel.set()
            if sc.thread is not threading.current_thread():
                sc.thread.join(5.0)
            sc.thread = None

