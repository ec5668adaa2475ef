"""`ScannerClient` over real byte streams (pty, TCP socket, loop://) against the emulator and
against misbehaving peers: commands, retries, NAKs, timeouts, garbage, other protocol versions,
images and calibration files, and the profile stream's loss recovery."""

import os
import threading
import time
import tty
import zlib

import numpy as np
import pytest

from ulscal.errors import UlscalError
from ulscal.protocol import ErrorCode, ScanEnd, encode_message, quantize_profile
from ulscal.protocol.client import (DeviceNakError, DeviceRestartedError, GarbageFloodError, NoReplyError,
                                    PortOpenError, ProfileLost, ProfileNotHeldError, ProfileReceived, ScanEnded,
                                    ScannerClient, VersionMismatchError)
from ulscal.protocol.framing import Frame, encode_frame
from ulscal.sim.emulator import EmulatedScanner, EmulatorConfig, FaultConfig, SyntheticSource, TcpLink

FAST = dict(motion_steps_per_s=1e6)
KW = dict(exposure_us=4000.0, threshold_dn=10.0, gain_db=0.0, laser_power_pct=100, laser_on=True)


def emulator(faults=None, **cfg):
    src = SyntheticSource(seed=11)
    return EmulatedScanner(src, config=EmulatorConfig(**{**FAST, "baud": 921600, **cfg}), faults=faults).start()


def expected(src, rec):
    return quantize_profile(src.profile(rec.step, rec.direction, **KW))


class FakePeer:
    """A pty whose other end is a thread that does ``behave(master_fd, stop)``."""

    def __init__(self, behave):
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.path = os.ttyname(slave)
        os.close(slave)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=behave, args=(self.master, self.stop), daemon=True)
        self.thread.start()

    def close(self):
        self.stop.set()
        self.thread.join(5)
        os.close(self.master)


def test_commands_params_status_and_typed_naks():
    em = emulator()
    try:
        with ScannerClient(em.port, baud=921600) as c:
            info = c.connect()
            assert (info.serial_number, info.image_height_px, info.protocol_version) == ("ULS100-SIM-0001", 582, "1.1")
            assert c.get_status().state.name == "BOOT"
            c.home()
            assert c.wait_idle(timeout_s=5).head_step == 0
            p = c.set_params(sector_start_step=-50, sector_end_step=50, step_size_steps=10, exposure_us=2501)
            assert (p.sector_start_step, p.exposure_us, p.n_profiles, p.direction) == (-50, 2500, 11, 1)
            with pytest.raises(DeviceNakError) as e:
                c.set_params(threshold_dn=0)
            assert e.value.error_code == ErrorCode.BAD_VALUE and "threshold_dn = 0" in str(e.value)
            assert isinstance(e.value, UlscalError)
            with pytest.raises(ProfileNotHeldError):
                c.retransmit_profile(3)
            with pytest.raises(ValueError):
                c.set_params(no_such_parameter=1)
            c.broadcast("laser", {"on": True})                     # no reply expected; executed
            assert c.get_status().laser_on is True
            assert c.stats.retries == 0 and c.stats.naks == 2
    finally:
        em.stop()


def test_late_replies_are_retried_with_the_retry_flag_and_executed_once():
    em = emulator(FaultConfig(late_rate=1.0, late_s=0.15))
    try:
        with ScannerClient(em.port, baud=921600, slack_s=0.0) as c:   # timeout ≈ 0.05 s < the 0.15 s delay
            c.connect()
            c.home()
            c.wait_idle(timeout_s=10)
            c.move_to_step(123)
            st = c.wait_idle(timeout_s=10)
            assert st.head_step == 123
            assert c.stats.retries > 0 and em.stats["retries_from_cache"] > 0
            assert em.stats["commands"]["move_to_step"] == 1 and em.stats["commands"]["home"] == 1
    finally:
        em.stop()


def test_a_silent_port_gives_no_reply_error_within_the_timeout():
    peer = FakePeer(lambda fd, stop: stop.wait())              # opens the line, never answers
    try:
        c = ScannerClient(peer.path, baud=115200, timeout_s=0.1)
        with pytest.raises(NoReplyError, match="check cable, baud rate and address") as e:
            c.connect()
        assert "4 attempts" in str(e.value) and peer.path in str(e.value)
        assert c.stats.commands == 1 and c.stats.retries == 3
        c.close()
    finally:
        peer.close()


def test_computed_timeouts_follow_the_wire_rules():
    c = ScannerClient("loop://", baud=115200, slack_s=0.0)
    t = c.reply_timeout_s("get_status")
    assert 0.05 < t < 0.2                        # 20 ms deadline + longest status-or-nak wire time + 30 ms
    assert c.reply_timeout_s("capture_image") > 1.0 and c.reply_timeout_s("cal_commit") > 2.0
    c.transaction.scanning = True
    assert c.reply_timeout_s("get_status") > t + 0.5          # + one maximum profile frame while scanning
    assert ScannerClient("loop://", baud=921600, slack_s=0.0).reply_timeout_s("get_status") < t


def test_garbage_flood_is_a_clear_error_within_the_timeout():
    def flood(fd, stop):
        rng = np.random.default_rng(0)
        while not stop.is_set():
            try:
                os.write(fd, rng.integers(0, 256, 256, dtype=np.uint8).tobytes())
            except BlockingIOError:
                pass
            time.sleep(0.002)

    peer = FakePeer(flood)
    try:
        c = ScannerClient(peer.path, baud=115200, timeout_s=0.1)
        with pytest.raises(GarbageFloodError, match="wrong baud rate") as e:
            c.connect()
        assert c.stats.commands == 1                         # given up within one command's attempts
        assert "bad frames" in str(e.value)
        c.close()
    finally:
        peer.close()


@pytest.mark.parametrize("variant", ["frame_version", "nak"])
def test_another_protocol_version_is_refused_naming_both(variant):
    """A peer of protocol 2.3: its frames carry version byte 0x23, or (a 1.x frame) it NAKs
    VERSION_MISMATCH. The client names both versions and then sends nothing more."""
    rx = []

    def v2(fd, stop):
        import select

        from ulscal.protocol import MessageDecoder

        dec = MessageDecoder(address=1)
        while not stop.is_set():
            r, _, _ = select.select([fd], [], [], 0.05)
            if not r:
                continue
            try:
                data = os.read(fd, 4096)
            except OSError:
                continue
            rx.append(data)
            for m in dec.feed(data):
                if not hasattr(m, "seq"):
                    continue
                if variant == "frame_version":     # frozen fields of identify_reply, then its own layout
                    body = m.seq.to_bytes(2, "little") + bytes([2, 3]) + b"\x07SN-V2-1"
                    os.write(fd, encode_frame(Frame(0x23, 1, 0, 0x81, 0, 0, body)))
                else:
                    os.write(fd, encode_message("nak", {"request_seq": m.seq, "request_id": m.msg_id,
                                                        "error_code": int(ErrorCode.VERSION_MISMATCH),
                                                        "detail": "device speaks 2.3"}, seq=0, src=1, dst=0))

    peer = FakePeer(v2)
    try:
        c = ScannerClient(peer.path, baud=115200, timeout_s=0.2)
        with pytest.raises(VersionMismatchError) as e:
            c.connect()
        assert c.stats.retries == 0                            # at the first answer, no retries
        msg = str(e.value)
        assert e.value.host_version == "1.1" and "upgrade the older side" in msg
        if variant == "frame_version":
            assert e.value.device_version == "2.3" and "2.3" in msg
        n_sent = c.stats.bytes_tx
        with pytest.raises(VersionMismatchError):
            c.get_status()
        assert c.stats.bytes_tx == n_sent                      # nothing more was sent
        c.close()
    finally:
        peer.close()


def test_port_that_cannot_be_opened_is_a_typed_error():
    with pytest.raises(PortOpenError, match="/dev/nonexistent-ulscal"):
        ScannerClient("/dev/nonexistent-ulscal").open()


def test_loop_url_own_frames_are_filtered_as_echo():
    """On loop:// the host hears its own frames (as on a 2-wire bus): dst ≠ 0, dropped silently."""
    c = ScannerClient("loop://", baud=115200, timeout_s=0.05)
    with pytest.raises(NoReplyError):
        c.connect()
    assert c.transaction.decoder.counters.not_addressed == 4 and c.stats.bad_frames == {}
    c.close()


def test_tcp_socket_url_images_and_calibration_files():
    em = EmulatedScanner(SyntheticSource(seed=2), link=TcpLink("127.0.0.1", 0),
                         config=EmulatorConfig(motion_steps_per_s=1e6, baud=921600, pace=False)).start()
    try:
        with ScannerClient(em.port, baud=921600) as c:
            assert em.port.startswith("socket://")
            c.connect()
            c.home()
            c.wait_idle(timeout_s=5)
            img, info = c.capture_image(laser_on=True)
            assert img.shape == (582, 752) and img.dtype == np.uint8 and info["laser_on"]
            assert int(img.max()) > 40                                   # the stripe is in it
            with pytest.raises(DeviceNakError) as e:
                c.download_calibration()
            assert e.value.error_code == ErrorCode.NO_CALIBRATION
            data = os.urandom(2500) + b"calibration"
            c.upload_calibration(data)
            assert c.download_calibration() == data and em.stored_calibration == data
            with pytest.raises(DeviceNakError) as e:
                c.command("cal_commit", {"total_bytes": 5, "crc32": zlib.crc32(b"12345")})
            assert e.value.error_code == ErrorCode.BAD_CHUNK
    finally:
        em.stop()


def scan(c, first, a, b, inc):
    c.home()
    c.wait_idle(timeout_s=5)
    c.laser(True)
    p = c.set_params(sector_start_step=a, sector_end_step=b, step_size_steps=inc)
    return list(c.scan_stream(first, p.n_profiles))


def test_stream_recovers_every_loss_by_retransmission_under_noise():
    """Acceptance 2 (recovery): bit flips, dropped bytes and garbage bursts on a paced link —
    every lost profile is detected and retransmitted while held; none lost, none twice, each
    bit for bit what the device sent."""
    f = FaultConfig(bit_flip_rate=3e-5, drop_rate=2e-5, garbage_rate=0.1, garbage_max_bytes=200, seed=5)
    em = emulator(f, baud=460800)
    try:
        with ScannerClient(em.port, baud=460800) as c:
            c.connect()
            evs = scan(c, 1000, -400, 400, 5)
        got = [e.record for e in evs if isinstance(e, ProfileReceived)]
        assert not [e for e in evs if isinstance(e, ProfileLost)]
        assert isinstance(evs[-1], ScanEnded) and evs[-1].reason == ScanEnd.COMPLETE
        idx = sorted(r.index for r in got)
        assert idx == list(range(1000, 1161))                    # every profile exactly once
        lo = em.source.sector_steps[0]
        for r in got:
            q = expected(em.source, r)
            assert np.array_equal(r.u_px, q.u_px) and np.array_equal(r.peak_dn, q.peak_dn)
            assert np.array_equal(r.quality, q.quality) and r.exposure_us == q.exposure_us
            assert r.timestamp_us == 1_000_000 + 40_000 * (r.step - lo)       # the virtual clock
        s = c.stats
        assert s.bad_frames.get("crc", 0) + s.bad_frames.get("cobs", 0) > 5        # the noise was real
        assert s.retransmit_requests > 3 and s.retransmitted == s.retransmit_requests
        assert s.lost_profiles == 0 and s.seq_lost >= s.retransmit_requests - 1
    finally:
        em.stop()


def test_profiles_no_longer_held_are_reported_lost_never_skipped():
    em = emulator(FaultConfig(disconnect_at_profile=10, disconnect_s=0.5), baud=460800, max_held_profiles=10)
    try:
        with ScannerClient(em.port, baud=460800) as c:
            c.connect()
            evs = scan(c, 0, 0, 600, 10)
        got = {e.record.index for e in evs if isinstance(e, ProfileReceived)}
        lost = {e.index for e in evs if isinstance(e, ProfileLost)}
        assert lost and not (got & lost)
        assert got | lost == set(range(61))                       # every index accounted for
        assert c.stats.lost_profiles == len(lost) and c.stats.retransmitted >= 1
    finally:
        em.stop()


def test_lost_scan_done_is_replaced_by_a_status_poll():
    class NoScanDone(EmulatedScanner):
        def _finish_scan(self):
            wire, kind = super()._finish_scan()
            return b"\x00", kind                                   # the frame is "lost on the line"

    em = NoScanDone(SyntheticSource(seed=1), config=EmulatorConfig(motion_steps_per_s=1e6, baud=921600)).start()
    try:
        with ScannerClient(em.port, baud=921600) as c:
            c.connect()
            evs = scan(c, 7, 0, 90, 10)
        end = evs[-1]
        assert isinstance(end, ScanEnded) and end.source == "status" and end.n_profiles == 10
        assert sorted(e.record.index for e in evs if isinstance(e, ProfileReceived)) == list(range(7, 17))
    finally:
        em.stop()


def test_device_restart_mid_scan_is_a_typed_error():
    em = emulator(FaultConfig(power_cut_at_profile=5, power_cut_s=0.2))
    try:
        with ScannerClient(em.port, baud=921600) as c:
            c.connect()
            with pytest.raises(DeviceRestartedError, match="restarted"):
                scan(c, 0, 0, 200, 10)
            assert c.restart_seen and c.get_status().state.name == "BOOT"
    finally:
        em.stop()


def test_sync_frame_resets_the_retry_cache():
    """A new host session (SYNC) whose first seq equals the old session's last one is executed,
    not answered from the cache of the previous host."""
    em = emulator()
    try:
        for _ in range(2):
            with ScannerClient(em.port, baud=921600) as c:
                c.connect()                                         # seq 0 with SYNC each time
        assert em.stats["commands"]["identify"] == 2 and em.stats["retries_from_cache"] == 0
    finally:
        em.stop()


def test_rs485_mode_is_set_on_the_port():
    import serial.rs485

    c = ScannerClient("loop://", baud=115200, rs485=True, timeout_s=0.05)
    c.open()
    mode = c.link.serial.rs485_mode
    assert isinstance(mode, serial.rs485.RS485Settings) and mode.rts_level_for_tx and not mode.rts_level_for_rx
    with pytest.raises(NoReplyError):
        c.identify()
    c.close()


def test_baud_and_address_changes_take_effect_after_the_reply():
    em = emulator(baud=115200)
    try:
        with ScannerClient(em.port, baud=115200) as c:
            c.connect()
            p = c.set_params(baud=921600)                    # the client switches and identifies again
            assert p.baud == 921600 and c.baud == 921600 and em.baud == 921600
            assert em.stats["commands"]["identify"] == 2
            c.set_params(address=17)
            assert c.address == 17 and c.get_status().state.name == "BOOT"
            assert em.address == 17
            with pytest.raises(DeviceNakError, match="baud = 1234"):
                c.set_params(baud=1234)
    finally:
        em.stop()
