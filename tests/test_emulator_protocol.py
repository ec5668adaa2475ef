"""The firmware emulator against PROTOCOL.md, driven by a hand-written host (the codec only, no
`ScannerClient`): replies, the retry cache, NAK codes, broadcasts, versioning, the hold buffer,
power-up state, stop, determinism of the sources, fault specs."""

import os
import select
import time
import tty

import numpy as np
import pytest

from ulscal.protocol import (ErrorCode, ErrorFlag, FrameFlag, MessageDecoder, ScanEnd, DeviceState, encode_message,
                             quantize_profile)
from ulscal.protocol.framing import Frame, encode_frame
from ulscal.sim.emulator import (EmulatedScanner, EmulatorConfig, FaultConfig, FaultSpecError, RenderedSource,
                                 SyntheticSource, parse_fault_specs)

FAST = dict(motion_steps_per_s=1e6, baud=921600)


class RawHost:
    """Opens the emulator's pty and speaks frames by hand."""

    def __init__(self, path):
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
        tty.setraw(self.fd)
        self.dec = MessageDecoder(address=0)
        self.seq = 0
        self.got = []

    def send(self, name, fields=None, *, seq=None, flags=0, dst=1):
        if seq is None:
            seq, self.seq = self.seq, self.seq + 1
        os.write(self.fd, encode_message(name, fields, seq=seq, src=0, dst=dst, flags=flags))
        return seq

    def send_raw(self, wire):
        os.write(self.fd, wire)

    def read(self, timeout=1.0, until=None):
        """Messages received within ``timeout`` (or until ``until(msg)`` is true)."""
        end = time.monotonic() + timeout
        out = []
        while self.got:
            m = self.got.pop(0)
            out.append(m)
            if until is not None and until(m):
                return out
        while time.monotonic() < end:
            r, _, _ = select.select([self.fd], [], [], end - time.monotonic())
            if not r:
                break
            items = self.dec.feed(os.read(self.fd, 65536))
            for k, m in enumerate(items):
                out.append(m)
                if until is not None and until(m):
                    self.got.extend(items[k + 1:])          # keep what came after, for the next read
                    return out
        return out

    def ask(self, name, fields=None, **kw):
        seq = self.send(name, fields, **kw)

        def is_reply(m):        # data replies carry request_seq; a replayed profile its REPLAY flag
            return getattr(m, "fields", {}).get("request_seq") == seq or (
                getattr(m, "name", "") == "profile" and m.flags & FrameFlag.REPLAY)

        msgs = self.read(2.0, until=is_reply)
        replies = [m for m in msgs if is_reply(m)]
        self.got[:0] = [m for m in msgs if not is_reply(m)]     # stream frames stay readable
        assert replies, f"no reply to {name}: {msgs}"
        return replies[-1]

    def close(self):
        os.close(self.fd)


@pytest.fixture
def device():
    em = EmulatedScanner(SyntheticSource(seed=3), config=EmulatorConfig(max_held_profiles=6, **FAST)).start()
    host = RawHost(em.port)
    yield em, host
    host.close()
    em.stop()


def home(host):
    assert host.ask("home").name == "ack"
    for _ in range(100):
        if host.ask("get_status")["state"] == DeviceState.IDLE:
            return
        time.sleep(0.01)
    raise AssertionError("not homed")


def test_identify_first_frame_sync_and_power_up_state(device):
    em, host = device
    r = host.ask("identify", flags=int(FrameFlag.SYNC))
    assert r.name == "identify_reply" and r["protocol_major"] == 1 and r["protocol_minor"] == 1
    assert r["serial_number"] == "ULS100-SIM-0001" and r["image_height_px"] == 582 and r["max_held_profiles"] == 6
    assert r.flags & FrameFlag.SYNC and r.seq == 0                 # the device's first frame since power-up
    st = host.ask("get_status")
    assert st.seq == 1 and not st.flags & FrameFlag.SYNC
    assert st["state"] == DeviceState.BOOT and st["error_flags"] & ErrorFlag.NOT_HOMED
    assert host.ask("start_scan", {"first_profile_index": 0})["error_code"] == ErrorCode.NOT_HOMED
    assert host.ask("move_to_step", {"step": 10})["error_code"] == ErrorCode.NOT_HOMED


def test_retry_is_answered_from_the_cache_and_not_executed_twice(device):
    em, host = device
    home(host)
    seq = host.send("move_to_step", {"step": 200})
    first = host.read(1.0, until=lambda m: m.name == "ack")[-1]
    host.send("move_to_step", {"step": 200}, seq=seq, flags=int(FrameFlag.RETRY))   # the ack "was lost"
    again = host.read(1.0, until=lambda m: m.name == "ack")[-1]
    assert again.seq == first.seq and again.flags & FrameFlag.RETRY and again["request_seq"] == seq
    assert em.stats["commands"]["move_to_step"] == 1 and em.stats["retries_from_cache"] == 1
    # the same seq without RETRY is a new command and is executed
    time.sleep(0.05)
    host.send("move_to_step", {"step": 100}, seq=seq)
    host.read(1.0, until=lambda m: m.name == "ack")
    assert em.stats["commands"]["move_to_step"] == 2


def test_naks_name_the_offending_value(device):
    em, host = device
    home(host)
    p = host.ask("get_params")
    fields = {k: p[k] for k in p.fields if k != "request_seq"}
    r = host.ask("set_params", {**fields, "sector_start_step": 9999})
    assert r.name == "nak" and r["error_code"] == ErrorCode.BAD_VALUE and "sector_start_step = 9999" in r["detail"]
    assert host.ask("get_params")["sector_start_step"] == fields["sector_start_step"]     # nothing changed
    r = host.ask("set_params", {**fields, "exposure_us": 4004})
    assert r.name == "params" and r["exposure_us"] == 4000                               # the sensor clock
    r = host.ask("retransmit_profile", {"profile_index": 5})
    assert r["error_code"] == ErrorCode.PROFILE_NOT_HELD and "not held" in r["detail"]
    assert host.ask("cal_read_info")["error_code"] == ErrorCode.NO_CALIBRATION
    # an unknown command id (CRC-valid): NAK UNKNOWN_MESSAGE; a body that does not parse: NAK BAD_BODY
    host.send_raw(encode_frame(Frame(0x10, 0, 1, 0x55, 77, 0, b"")))
    r = host.read(1.0, until=lambda m: m.name == "nak")[-1]
    assert r["error_code"] == ErrorCode.UNKNOWN_MESSAGE and r["request_seq"] == 77 and r["request_id"] == 0x55
    host.send_raw(encode_frame(Frame(0x10, 0, 1, 0x05, 78, 0, b"\x01")))          # move_to_step needs 4 bytes
    r = host.read(1.0, until=lambda m: m.name == "nak")[-1]
    assert r["error_code"] == ErrorCode.BAD_BODY and r["request_seq"] == 78


def test_no_reply_to_corrupt_frames_broadcasts_or_other_addresses(device):
    em, host = device
    wire = bytearray(encode_message("get_status", None, seq=40, src=0, dst=1))
    wire[5] ^= 0x10                                                      # CRC fails
    host.send_raw(bytes(wire))
    host.send("get_status", dst=7)                                       # another device
    host.send("laser", {"on": True}, dst=255)                            # broadcast: executed, never answered
    assert host.read(0.3) == []
    assert host.ask("get_status")["laser_on"] is True
    assert em.stats["rx_bad_frames"] >= 1


def test_another_major_version_gets_identify_reply_or_version_mismatch(device):
    em, host = device
    host.send_raw(encode_frame(Frame(0x21, 0, 1, 0x01, 9, 0, b"")))      # identify, protocol 2.1
    r = host.read(1.0, until=lambda m: m.name == "identify_reply")[-1]
    assert r["request_seq"] == 9 and r.version == 0x11                   # answered in its own version
    host.send_raw(encode_frame(Frame(0x21, 0, 1, 0x09, 10, 0, b"")))     # get_status, protocol 2.1
    r = host.read(1.0, until=lambda m: m.name == "nak")[-1]
    assert r["error_code"] == ErrorCode.VERSION_MISMATCH and "2.1" in r["detail"]


def test_scan_stream_hold_buffer_busy_and_scan_done(device):
    em, host = device
    home(host)
    p = host.ask("get_params")
    fields = {k: p[k] for k in p.fields if k != "request_seq"}
    host.ask("set_params", {**fields, "sector_start_step": 100, "sector_end_step": 10, "step_size_steps": 10})
    host.ask("laser", {"on": True})
    host.ask("start_scan", {"first_profile_index": 50})
    msgs = host.read(5.0, until=lambda m: m.name == "scan_done")
    profs = [m.profile for m in msgs if m.name == "profile"]
    done = msgs[-1]
    assert done.name == "scan_done" and done["reason"] == ScanEnd.COMPLETE
    assert (done["first_profile_index"], done["n_profiles"]) == (50, 10)
    assert [r.index for r in profs] == list(range(50, 60))
    assert [r.step for r in profs] == list(range(100, 0, -10)) and {r.direction for r in profs} == {-1}
    seqs = [m.seq for m in msgs if m.name in ("profile", "scan_done")]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))            # +1 per frame
    st = host.ask("get_status")
    assert (st["next_profile_index"], st["held_first_index"], st["held_count"]) == (60, 54, 6)
    r = host.ask("retransmit_profile", {"profile_index": 57})
    assert r.name == "profile" and r.flags & FrameFlag.REPLAY and r.profile.same_as(profs[7])
    assert host.ask("retransmit_profile", {"profile_index": 53})["error_code"] == ErrorCode.PROFILE_NOT_HELD
    # a long scan: not-while-scanning commands get BUSY, stop_scan ends it with STOPPED
    host.ask("set_params", {**fields, "sector_start_step": -4000, "sector_end_step": 4000, "step_size_steps": 1})
    host.ask("start_scan", {"first_profile_index": 0})
    host.read(0.2)
    assert host.ask("move_to_step", {"step": 0})["error_code"] == ErrorCode.BUSY
    assert host.ask("get_status")["state"] == DeviceState.SCANNING
    assert host.ask("stop_scan").name == "ack"
    done = host.read(2.0, until=lambda m: m.name == "scan_done")[-1]
    assert done["reason"] == ScanEnd.STOPPED and 0 < done["n_profiles"] < 8001


def test_power_cut_comes_back_in_boot_with_sync_and_empty_hold_buffer():
    em = EmulatedScanner(SyntheticSource(seed=3), config=EmulatorConfig(**FAST),
                         faults=FaultConfig(power_cut_at_profile=4, power_cut_s=0.3)).start()
    host = RawHost(em.port)
    try:
        home(host)
        host.ask("laser", {"on": True})
        p = host.ask("get_params")
        fields = {k: p[k] for k in p.fields if k != "request_seq"}
        host.ask("set_params", {**fields, "sector_start_step": 0, "sector_end_step": 90, "step_size_steps": 10})
        host.ask("start_scan", {"first_profile_index": 0})
        msgs = host.read(1.0)
        assert [m.profile.index for m in msgs if m.name == "profile"] == [0, 1, 2, 3]
        assert not any(m.name == "scan_done" for m in msgs)              # the scan died with the power
        time.sleep(0.3)
        st = host.ask("get_status")
        assert st.flags & FrameFlag.SYNC and st.seq == 0
        assert st["state"] == DeviceState.BOOT and st["error_flags"] & ErrorFlag.BROWNOUT
        assert st["held_count"] == 0 and em.stats["power_cuts"] == 1
        assert host.ask("get_params")["sector_end_step"] != 90          # parameters back at their defaults
    finally:
        host.close()
        em.stop()


def test_sources_are_deterministic_per_seed_step_and_direction():
    kw = dict(exposure_us=4000.0, threshold_dn=10.0, gain_db=0.0, laser_power_pct=100, laser_on=True)
    a, b = SyntheticSource(seed=1), SyntheticSource(seed=1)
    assert a.profile(120, 1, **kw).same_as(b.profile(120, 1, **kw))
    assert not a.profile(120, 1, **kw).same_as(a.profile(120, -1, **kw))
    assert not a.profile(120, 1, **kw).same_as(SyntheticSource(seed=2).profile(120, 1, **kw))
    assert a.profile(120, 1, **{**kw, "laser_on": False}).valid.sum() == 0


def test_rendered_source_detects_the_true_stripe_deterministically(tmp_path):
    from ulscal.scanner.device import load_device
    from ulscal.sim.scene import Scene

    dev = load_device("uls100")
    src = RenderedSource(dev, Scene.wall(1.0, yaw_deg=10.0), seed=4, truth_dir=tmp_path)
    kw = dict(exposure_us=src.default_exposure_us(), threshold_dn=10.0, gain_db=0.0, laser_power_pct=100,
              laser_on=True)
    r1 = quantize_profile(src.profile(-200, 1, **kw))
    r2 = quantize_profile(RenderedSource(dev, Scene.wall(1.0, yaw_deg=10.0), seed=4).profile(-200, 1, **kw))
    assert r1.same_as(r2)
    z = np.load(tmp_path / "step_-200_+1.npz")
    rows = z["rows"]
    ok = r1.valid[rows]
    assert ok.mean() > 0.95 and z["p_body"].shape == (rows.size, 3)
    err = r1.u_px[rows][ok] - z["u_px"][ok]
    assert 0.05 < np.sqrt(np.mean(err ** 2)) < 0.5                # speckle-limited, ≥ 0.1 px-ish, not exact
    assert np.all((r1.quality & 1) == r1.valid)


def test_fault_specs_parse_and_reject_nonsense():
    f = parse_fault_specs(["bitflip=1e-4,drop=2e-5", "garbage=0.1:64", "late=0.2:0.5", "disconnect=30:1.5",
                           "power-cut=40", "seed=9"])
    assert (f.bit_flip_rate, f.drop_rate, f.garbage_rate, f.garbage_max_bytes) == (1e-4, 2e-5, 0.1, 64)
    assert (f.late_rate, f.late_s, f.disconnect_at_profile, f.disconnect_s) == (0.2, 0.5, 30, 1.5)
    assert (f.power_cut_at_profile, f.power_cut_s, f.seed) == (40, 1.0, 9) and f.any
    assert not parse_fault_specs([]).any
    for bad in ("bitflip", "bitflip=2", "wobble=1", "late=x"):
        with pytest.raises(FaultSpecError):
            parse_fault_specs([bad])
