"""Scan sessions (`ulscal.capture.session`) against the emulator: every planned profile exactly
once and bit for bit the one of an uninterrupted scan, whatever the link and the device do."""

import numpy as np
import pytest

from ulscal.calib.calfile import write_calibration
from ulscal.calib.errors import SerialNumberMismatch
from ulscal.capture.errors import HeaderMismatchError
from ulscal.capture.rawfile import iter_profiles, summarize
from ulscal.capture.session import ScanConfig, plan_steps, run_scan, _kinematics
from ulscal.sim.synthetic import true_calibration
from ulscal.scanner.device import load_device
from ulscal.sim.emulator import EmulatedScanner, EmulatorConfig, FaultConfig, SyntheticSource, TcpLink

DEV = load_device("uls100")
SECTOR = (-5.0, 5.0, 0.18)          # 56 profiles of 582 rows


@pytest.fixture(scope="module")
def cal(tmp_path_factory):
    p = tmp_path_factory.mktemp("cal") / "cal.json"
    write_calibration(p, true_calibration(DEV))
    return p


def capture(cal, out, *, faults=None, held=2048, baud=921600, link=None, sector=SECTOR, **kw):
    em = EmulatedScanner(SyntheticSource.for_device(DEV, seed=5), link=link,
                         config=EmulatorConfig(baud=baud, max_held_profiles=held, motion_steps_per_s=1e5),
                         faults=faults).start()
    try:
        cfg = ScanConfig(em.port, cal, out, *sector, baud=baud, temperature_c=12.0, salinity_psu=33.0,
                         fsync="never", **kw)
        res = run_scan(cfg, progress=False)
    finally:
        em.stop()
    return res, em.stats


def profiles(path):
    with iter_profiles(path) as s:
        out = {r.index: r for r in s}
    return out, s.summary


@pytest.fixture(scope="module")
def reference(cal, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "ref.ulsraw"
    res, _ = capture(cal, out)
    assert res.complete and res.received == 56 and res.retransmitted == 0
    return profiles(out)[0]


def same_as_reference(path, reference):
    got, summary = profiles(path)
    assert summary.intact and not summary.duplicates and summary.complete
    assert sorted(got) == list(range(56))
    for i, r in got.items():
        assert r.same_as(reference[i]), i
    return summary


def test_uninterrupted_capture_records_plan_water_and_calibration(reference, cal, tmp_path):
    from ulscal.capture.rawfile import read_header

    out = tmp_path / "a.ulsraw"
    res, _ = capture(cal, out)
    h = read_header(out)
    assert h.serial_number == "ULS100-SIM-0001" and h.device_name == "uls100" and h.rows_per_profile == 582
    assert (h.temperature_c, h.salinity_psu) == (12.0, 33.0)
    st = plan_steps(_kinematics(true_calibration(DEV)), *SECTOR)
    assert h.notes["scan_steps"] == st.to_dict() and h.plan.n_profiles == st.n_profiles == 56
    assert h.plan.step_deg == pytest.approx(10 * DEV.head.step_deg)
    s = same_as_reference(out, reference)
    kinds = [e["kind"] for e in s.events]
    assert kinds[0] == "session_start" and kinds[-1] == "session_end"
    assert res.link_use > 0 and res.profiles_per_s > 0


def test_noisy_link_every_loss_recovered_by_retransmission(reference, cal, tmp_path):
    """Acceptance 2 (recovery) end to end: bit flips and dropped bytes in both directions,
    garbage bursts, late replies — every loss detected and retransmitted while held."""
    out = tmp_path / "noisy.ulsraw"
    f = FaultConfig(bit_flip_rate=1.5e-4, drop_rate=5e-5, garbage_rate=0.1, late_rate=0.05, late_s=0.2, seed=2)
    res, em = capture(cal, out, faults=f, baud=460800)
    same_as_reference(out, reference)
    assert em["bits_flipped"] + em["bytes_dropped"] > 5 and em["garbage_bytes"] > 0
    st = res.link_stats
    assert res.retransmitted > 0 and st["retransmit_requests"] == st["retransmitted"] == res.retransmitted
    assert res.lost_on_link == 0 and res.reacquired == 0


def test_profiles_not_held_any_more_are_reacquired_by_scanning_again(reference, cal, tmp_path):
    out = tmp_path / "gap.ulsraw"
    res, em = capture(cal, out, faults=FaultConfig(disconnect_at_profile=20, disconnect_s=0.6), held=6,
                      baud=460800)
    s = same_as_reference(out, reference)
    assert res.lost_on_link > 0 and res.reacquired >= res.lost_on_link and em["scans"] >= 2
    assert "profile_lost" in [e["kind"] for e in s.events]


def test_power_cut_mid_scan_rehomes_and_completes(reference, cal, tmp_path):
    out = tmp_path / "power.ulsraw"
    res, em = capture(cal, out, faults=FaultConfig(power_cut_at_profile=30, power_cut_s=0.5))
    s = same_as_reference(out, reference)
    assert em["power_cuts"] == 1 and em["commands"]["home"] == 2
    kinds = [e["kind"] for e in s.events]
    assert "disconnect" in kinds and "reconnect" in kinds and "device_restart" in kinds


def test_tcp_connection_dropped_mid_scan_is_reconnected(reference, cal, tmp_path):
    out = tmp_path / "tcp.ulsraw"
    res, em = capture(cal, out, faults=FaultConfig(disconnect_at_profile=25, disconnect_s=0.5),
                      link=TcpLink("127.0.0.1", 0))
    s = same_as_reference(out, reference)
    assert res.disconnects == 1 and res.link_stats["reconnects"] >= 1
    assert [e["kind"] for e in s.events].count("reconnect") == 1


def test_calibration_of_another_device_is_refused_before_writing(cal, tmp_path):
    other = tmp_path / "other.json"
    write_calibration(other, true_calibration(DEV, serial_number="ULS100-SIM-0042"))
    out = tmp_path / "x.ulsraw"
    with pytest.raises(SerialNumberMismatch, match="ULS100-SIM-0042.*ULS100-SIM-0001"):
        capture(other, out)
    assert not out.exists()


def test_resume_of_a_capture_of_another_sector_is_refused(cal, tmp_path):
    out = tmp_path / "y.ulsraw"
    capture(cal, out)
    before = out.stat().st_size
    with pytest.raises(HeaderMismatchError, match="scan_plan"):
        capture(cal, out, sector=(-4.0, 5.0, 0.18))
    assert summarize(out).n_profiles == 56 and out.stat().st_size == before


def test_plan_snaps_into_the_mechanical_sector():
    kin = _kinematics(true_calibration(DEV))
    st = plan_steps(kin, -85.0, 85.0, 0.018)
    for s in (st.first_step, st.last_step):
        assert -85.0 <= s * kin.step_deg + kin.zero_offset_deg <= 85.0
    assert st.n_profiles == st.last_step - st.first_step + 1 > 9400 and st.direction == 1
    down = plan_steps(kin, 10.0, -10.0, 1.0)
    assert down.direction == -1 and down.step_of(1) == down.first_step - 56
    assert np.isclose(down.step_size_steps * kin.step_deg, 1.008)


def test_device_fault_stops_the_scan_with_a_typed_error_and_keeps_the_capture(cal, tmp_path):
    from ulscal.capture.session import DeviceFaultError

    st = plan_steps(_kinematics(true_calibration(DEV)), *SECTOR)
    bad = st.step_of(20)

    class FailingSource(SyntheticSource):
        def profile(self, step, direction, **kw):
            if step == bad:
                raise RuntimeError("sensor readout timeout")
            return super().profile(step, direction, **kw)

    em = EmulatedScanner(FailingSource.for_device(DEV, seed=5),
                         config=EmulatorConfig(baud=921600, motion_steps_per_s=1e5)).start()
    out = tmp_path / "fault.ulsraw"
    try:
        with pytest.raises(DeviceFaultError, match="sensor readout timeout") as e:
            run_scan(ScanConfig(em.port, cal, out, *SECTOR, baud=921600, fsync="never"), progress=False)
    finally:
        em.stop()
    assert e.value.error_flags
    s = summarize(out)
    assert s.n_profiles == 20 and not s.complete and "device_error" in [ev["kind"] for ev in s.events]


# ----------------------------------------------------------------------------- the mechanical sector's ends
def _cal_with_zero_offset_error(tmp_path, dz_deg):
    d = true_calibration(DEV).to_dict()
    d["head"]["zero_offset_deg"] += dz_deg        # a calibrated zero offset a fraction of a step off the firmware's
    p = tmp_path / f"cal_{dz_deg:+.3f}.json"
    write_calibration(p, d)
    return p


@pytest.mark.parametrize("dz_deg, sector", [(-0.006, (84.7, 85.0, 0.018)), (0.012, (-85.0, -84.7, 0.018)),
                                            (-0.006, (85.0, 84.7, 0.018))])
def test_a_scan_to_the_end_stop_fits_the_devices_sector(tmp_path, dz_deg, sector):
    # the documented full-resolution scan reaches the mechanical sector's ends; with the calibrated
    # zero offset a fraction of a step off, the host's plan rounded one step past the device's last
    # step and set_params was refused (NAK BAD_VALUE "outside the mechanical sector -4745..4698")
    from ulscal.calib.calfile import read_calibration
    from ulscal.capture.rawfile import read_header

    lo, hi = SyntheticSource.for_device(DEV).sector_steps
    cal = _cal_with_zero_offset_error(tmp_path, dz_deg)
    st = plan_steps(_kinematics(read_calibration(cal)), *sector)
    assert min(st.first_step, st.last_step) < lo or max(st.first_step, st.last_step) > hi   # the plan leaves it
    out = tmp_path / "end.ulsraw"
    res, _ = capture(cal, out, sector=sector)
    assert res.complete and res.sector_trimmed_steps == 1
    h = read_header(out)
    got = profiles(out)[0]
    steps = [got[i].step for i in range(res.n_planned)]
    assert lo <= min(steps) and max(steps) <= hi and (lo in steps or hi in steps), steps
    assert np.all(np.abs(np.diff(steps)) == 1) and h.notes["sector_trimmed_steps"] == 1
    assert res.device["sector_steps"] == (lo, hi)


def test_a_plan_far_outside_the_devices_sector_is_refused_before_writing(tmp_path):
    from ulscal.capture.session import CaptureSetupError

    cal = _cal_with_zero_offset_error(tmp_path, -0.3)          # 17 steps: not a rounding difference
    out = tmp_path / "far.ulsraw"
    with pytest.raises(CaptureSetupError, match=r"leave the device's mechanical sector -4745\.\.4698 by 17 steps \(0\.306°\)"):
        capture(cal, out, sector=(84.0, 85.0, 0.018))
    assert not out.exists()


def test_fit_plan_to_device_keeps_the_spacing_and_leaves_a_fitting_plan_alone():
    from ulscal.capture.session import ScanSteps, fit_plan_to_device

    st = ScanSteps(-4746, 3, 1, 10, 0.018)                       # -4746 … -4719
    assert fit_plan_to_device(st, None) == (st, 0)
    assert fit_plan_to_device(st, (-4746, 4698)) == (st, 0)
    f, n = fit_plan_to_device(st, (-4745, 4698))
    assert (f.first_step, f.step_size_steps, f.direction, f.last_step) == (-4745, 3, 1, -4721) and n == 1 + 2
    down = ScanSteps(4700, 2, -1, 5, 0.018)                      # 4700 … 4692
    f, n = fit_plan_to_device(down, (-4745, 4698))
    assert (f.first_step, f.last_step, f.n_profiles) == (4698, 4692, 4) and n == 2
