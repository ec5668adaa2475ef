"""The raw capture file: lossless round trip, torn tails at every byte, resume, damage, fsync policy."""

import json
import os
import stat
import struct
import warnings
import zlib

import numpy as np
import pytest

from ulscal.capture import rawfile
from ulscal.capture.errors import (CaptureDamageWarning, CaptureLockedError, DuplicateProfileError,
                                   HeaderMismatchError, RawCaptureError, RawCaptureFormatError)
from ulscal.capture.rawfile import (CaptureHeader, InvalidProfileError, RawCaptureWriter, ScanPlan, decode_profile,
                                    encode_profile, is_capture_file, iter_profiles, read_header, summarize)
from ulscal.protocol.profile import LOW_SNR, SATURATED, VALID, ProfileRecord

CAL = "3" * 64


def header(n=12, rows=24, serial="ULS100-SIM-0001", checksum=CAL, **kw):
    return CaptureHeader(serial, "uls100", checksum, 10.0, 35.0, ScanPlan(-10.0, 10.0, 0.018 * 100, n),
                         rows_per_profile=rows, **kw)


def stripe(i, rows=24, quant=None, seed=0):
    """A plausible profile: smooth stripe with noise, some rows without stripe."""
    rng = np.random.default_rng([seed, i])
    v = np.arange(rows)
    q = np.where((v > 2) & (v < rows - 2), VALID, 0).astype(np.uint8)
    q[rows // 4] |= SATURATED
    q[rows // 3] |= LOW_SNR
    u = np.where(q & VALID, 380.0 + 30.0 * np.sin(v / 9.0 + i) + rng.normal(0, 0.1, rows), 0.0)
    pk = np.where(q & VALID, 90.0 + rng.normal(0, 5.0, rows), 0.0)
    if quant:
        u, pk = np.round(u * quant) / quant, np.round(pk)
    return ProfileRecord(i, 100 * i - 500, 1 if i % 3 else -1, 40_000 * i + 7, 4000.0, u, pk, q)


def ends_after_each_append(path, hdr, records, **kw):
    """Write a capture; return the file size after the header and after every record."""
    ends = []
    with RawCaptureWriter.create(path, hdr, **kw) as w:
        ends.append(path.stat().st_size)
        for r in records:
            w.append(r)
            ends.append(path.stat().st_size)
    return ends


@pytest.fixture
def no_fsync(monkeypatch):
    """fsync is about durability, not content: skip it where a test only checks content."""
    monkeypatch.setattr(os, "fsync", lambda fd: None)


# ----------------------------------------------------------------------------- records
def test_profile_codec_is_bit_exact_for_any_float64():
    rng = np.random.default_rng(1)
    for k in range(20):
        n = int(rng.integers(0, 700))
        u = rng.integers(0, 2**64, n, dtype=np.uint64).view(np.float64)        # NaN payloads, inf, subnormals
        pk = rng.integers(0, 2**64, n, dtype=np.uint64).view(np.float64)
        q = rng.integers(0, 256, n).astype(np.uint8)
        r = ProfileRecord(k, int(rng.integers(-2**62, 2**62)), 1, int(rng.integers(0, 2**62)), float(rng.normal()),
                          u, pk, q)
        back = decode_profile(encode_profile(r))
        assert np.array_equal(back.u_px.view(np.uint64), u.view(np.uint64))
        assert np.array_equal(back.peak_dn.view(np.uint64), pk.view(np.uint64))
        assert np.array_equal(back.quality, q)
        assert (back.index, back.step, back.direction, back.timestamp_us) == (r.index, r.step, r.direction,
                                                                              r.timestamp_us)
    special = np.array([-0.0, 0.0, np.nan, -np.inf, 5e-324, 2.0**60, -3.25, 1e300])
    r = ProfileRecord(0, 0, -1, 0, 0.5, special, special[::-1].copy(), np.zeros(8, np.uint8))
    back = decode_profile(encode_profile(r))
    assert np.array_equal(back.u_px.view(np.uint64), special.view(np.uint64))       # -0.0 stays -0.0


def test_fixed_point_stripes_are_compact_and_exact():
    raw = 582 * (8 + 8 + 1)
    full = [encode_profile(stripe(i, 582)) for i in range(20)]
    fixed = [encode_profile(stripe(i, 582, quant=256)) for i in range(20)]
    for i, (a, b) in enumerate(zip(full, fixed)):
        assert decode_profile(a).same_as(stripe(i, 582))
        assert decode_profile(b).same_as(stripe(i, 582, quant=256))
    assert np.mean([len(p) for p in full]) < 0.8 * raw              # byte shuffle + zlib on noisy float64
    assert np.mean([len(p) for p in fixed]) < 0.15 * raw            # 1/256-px columns, whole-DN peaks
    empty = ProfileRecord(3, 0, 1, 0, 1.0, np.zeros(582), np.zeros(582), np.zeros(582, np.uint8))
    assert len(encode_profile(empty)) == 40 + 3 * 8 + 8 + 8 + 1         # fixed part + three constant blocks


def test_records_that_cannot_be_stored_exactly_are_refused():
    r = stripe(0)
    with pytest.raises(InvalidProfileError, match="timestamp_us"):
        encode_profile(ProfileRecord(0, 0, 1, 1.5, 1.0, r.u_px, r.peak_dn, r.quality))
    with pytest.raises(InvalidProfileError, match="≥ 0"):
        encode_profile(ProfileRecord(-1, 0, 1, 0, 1.0, r.u_px, r.peak_dn, r.quality))
    with pytest.raises(InvalidProfileError, match="int64"):
        encode_profile(ProfileRecord(0, 2**63, 1, 0, 1.0, r.u_px, r.peak_dn, r.quality))


def test_header_round_trip_and_schema(tmp_path):
    h = header(notes={"operator": "A. N. Other", "site": "harbour"})
    assert CaptureHeader.from_dict(json.loads(json.dumps(h.to_dict()))) == h
    d = h.to_dict()
    for key in ("device", "calibration_checksum", "water", "scan_plan", "software_version", "started_utc", "host"):
        assert key in d
    assert d["schema"] == "ulscal.rawcapture/1" and d["scan_plan"]["n_profiles"] == 12
    with pytest.raises(RawCaptureFormatError, match="unknown header key"):
        CaptureHeader.from_dict({**d, "colour": "blue"})
    with pytest.raises(RawCaptureFormatError, match="missing"):
        CaptureHeader.from_dict({k: v for k, v in d.items() if k != "water"})
    with pytest.raises(RawCaptureFormatError, match="calibration_checksum"):
        header(checksum="ABC")
    with pytest.raises(RawCaptureFormatError, match="step_deg"):
        ScanPlan(0, 1, 0.0, 3)
    assert ScanPlan.from_sector(-85.0, 85.0, 0.018).n_profiles == 9445


# ----------------------------------------------------------------------------- round trip
def test_write_read_round_trip_with_events_and_end(tmp_path):
    p = tmp_path / "scan.ulsraw"
    recs = [stripe(i) for i in range(12)]
    h = header()
    with RawCaptureWriter.create(p, h) as w:
        for r in recs[:6]:
            w.append(r)
        w.add_event("disconnect", "link lost", port="/dev/ttyUSB0", bytes_lost=np.int64(17))
        w.add_event("reconnect", "link back")
        for r in recs[6:]:
            w.append(r)
        end = w.finish()
    assert end["complete"] and end["n_profiles"] == 12 and w.closed
    assert is_capture_file(p) and read_header(p) == h
    with warnings.catch_warnings():
        warnings.simplefilter("error")                      # an intact file warns about nothing
        stream = iter_profiles(p)
        got = list(stream)
    assert len(got) == 12 and all(a.same_as(b) for a, b in zip(got, recs))
    s = stream.summary
    assert s.finished and s.intact and s.complete and s.torn_bytes == 0 and not s.damaged
    assert [e["kind"] for e in s.events] == ["disconnect", "reconnect"]
    assert s.events[0]["data"] == {"port": "/dev/ttyUSB0", "bytes_lost": 17} and s.events[0]["n_profiles"] == 6
    chunks = list(iter_profiles(p, chunk_profiles=5))
    assert [len(c) for c in chunks] == [5, 5, 2]
    assert all(a.same_as(b) for a, b in zip([r for c in chunks for r in c], recs))
    sm = summarize(p)
    assert sm.n_profiles == 12 and sm.missing == [] and sm.next_index == 12 and sm.complete
    json.dumps(sm.to_dict())
    with pytest.raises(RawCaptureError, match="once"):
        iter(stream)


def test_duplicate_refused_and_other_writer_errors(tmp_path):
    p = tmp_path / "d.ulsraw"
    w = RawCaptureWriter.create(p, header())
    w.append(stripe(0))
    size = p.stat().st_size
    with pytest.raises(DuplicateProfileError, match="profile 0") as ei:
        w.append(stripe(0, seed=9))
    assert ei.value.index == 0 and p.stat().st_size == size and 0 in w
    with pytest.raises(InvalidProfileError, match="rows"):
        w.append(stripe(1, rows=30))
    with pytest.raises(ValueError, match="kind"):
        w.add_event("Not A Kind")
    with pytest.raises(CaptureLockedError):
        RawCaptureWriter.resume(p)                          # the first writer still holds it
    w.close()
    with pytest.raises(RawCaptureError, match="closed"):
        w.append(stripe(2))
    with pytest.raises(RawCaptureError, match="exists"):
        RawCaptureWriter.create(p, header())
    with pytest.raises(ValueError, match="fsync"):
        RawCaptureWriter.create(tmp_path / "e.ulsraw", header(), fsync="sometimes")
    assert not (tmp_path / "e.ulsraw").exists()


def test_not_a_capture_and_newer_versions_are_refused(tmp_path):
    junk = tmp_path / "junk.ulsraw"
    junk.write_bytes(b"PK\x03\x04 this is a zip file" * 4)
    assert not is_capture_file(junk)
    for fn in (read_header, summarize, lambda q: list(iter_profiles(q))):
        with pytest.raises(RawCaptureFormatError, match="not a .ulsraw"):
            fn(junk)
    newer = tmp_path / "v2.ulsraw"
    pre = struct.pack("<8sHH", rawfile.MAGIC, 2, 0)
    newer.write_bytes(pre + struct.pack("<I", zlib.crc32(pre)) + b"\0" * 40)
    with pytest.raises(RawCaptureFormatError, match="version 2"):
        summarize(newer)
    with pytest.raises(RawCaptureError, match="no such"):
        summarize(tmp_path / "absent.ulsraw")


# ----------------------------------------------------------------------------- torn tails
def test_truncation_at_every_byte_keeps_exactly_the_complete_prefix(tmp_path, no_fsync):
    p = tmp_path / "t.ulsraw"
    recs = [stripe(i, rows=6) for i in range(5)]
    ends = ends_after_each_append(p, header(n=5, rows=6), recs, fsync="never")
    data = p.read_bytes()
    cut = tmp_path / "cut.ulsraw"
    for n in range(len(data) + 1):
        cut.write_bytes(data[:n])
        complete = sum(e <= n for e in ends[1:])
        if n < ends[0]:                                  # the header itself is torn
            with pytest.raises(RawCaptureFormatError):
                read_header(cut)
            s = summarize(cut)
            assert s.header is None and s.n_profiles == 0 and s.torn_bytes == (n if n < 16 else n - 16)
            continue
        with warnings.catch_warnings(record=True) as ws:
            warnings.simplefilter("always")
            stream = iter_profiles(cut)
            got = list(stream)
        assert len(got) == complete, n
        assert all(a.same_as(b) for a, b in zip(got, recs))
        last_end = max(e for e in ends if e <= n)
        assert stream.summary.torn_bytes == n - last_end and stream.summary.good_end == last_end
        assert not stream.summary.damaged
        assert bool(ws) == (n != last_end) and all(w.category is CaptureDamageWarning for w in ws)


def test_resume_after_truncation_at_random_bytes_gives_the_uninterrupted_capture(tmp_path, no_fsync):
    rows, N = 24, 12
    recs = [stripe(i, rows) for i in range(N)]
    ref = tmp_path / "ref.ulsraw"
    ends = ends_after_each_append(ref, header(N, rows), recs)
    data = ref.read_bytes()
    rng = np.random.default_rng(7)
    cuts = sorted(set(rng.integers(ends[0], len(data), 40).tolist()) | {ends[0], ends[3] + 1, len(data) - 1})
    for k, n in enumerate(cuts):
        p = tmp_path / f"r{k}.ulsraw"
        p.write_bytes(data[:n])
        w = RawCaptureWriter.resume(p, expect=header(N, rows))
        st = w.resumed
        complete = sum(e <= n for e in ends[1:])
        assert st.n_profiles == complete and st.next_index == complete
        assert st.missing == list(range(complete, N)) and st.gaps == []
        assert st.torn_bytes == n - max(e for e in ends if e <= n)
        side = tmp_path / f"r{k}.ulsraw.torn-1"
        if st.torn_bytes:                                 # the torn tail is kept, not deleted
            assert w.torn_sidecar == side and side.read_bytes() == data[n - st.torn_bytes:n]
        else:
            assert w.torn_sidecar is None and not side.exists()
        for i in w.missing():
            w.append(recs[i])
        w.finish()
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            stream = iter_profiles(p)
            got = list(stream)
        assert [r.index for r in got] == list(range(N))                          # each exactly once
        assert all(a.same_as(b) for a, b in zip(got, recs))
        s = stream.summary
        assert s.intact and s.complete and [e["kind"] for e in s.events] == ["resume"]
        assert s.events[0]["data"]["torn_bytes"] == st.torn_bytes


def test_torn_twice_keeps_both_sidecars(tmp_path, no_fsync):
    p = tmp_path / "x.ulsraw"
    recs = [stripe(i) for i in range(6)]
    ends = ends_after_each_append(p, header(6), recs[:3])
    p.write_bytes(p.read_bytes()[:ends[3] - 5])
    w = RawCaptureWriter.resume(p)
    w.append(recs[2])
    w.close()
    with open(p, "ab") as f:
        f.write(b"\xa5ULR\x02garbage")
    w = RawCaptureWriter.resume(p)
    assert w.torn_sidecar.name == "x.ulsraw.torn-2" and (tmp_path / "x.ulsraw.torn-1").exists()
    assert w.resumed.torn_bytes == 12 and w.next_index == 3
    w.close()


def test_interrupted_while_creating_restarts_with_the_expected_header(tmp_path):
    p = tmp_path / "c.ulsraw"
    ends = ends_after_each_append(p, header(), [])
    partial = p.read_bytes()[:ends[0] - 30]
    p.write_bytes(partial)
    with pytest.raises(RawCaptureFormatError, match="interrupted|no intact header"):
        read_header(p)
    with pytest.raises(RawCaptureFormatError, match="expect"):
        RawCaptureWriter.resume(p)
    w = RawCaptureWriter.resume(p, expect=header())
    assert (tmp_path / "c.ulsraw.torn-1").read_bytes() == partial
    w.append(stripe(0))
    w.close()
    assert read_header(p).serial_number == header().serial_number
    assert [r.index for r in iter_profiles(p)] == [0]


def test_a_file_of_another_scan_without_profiles_is_moved_aside_not_blocking(tmp_path):
    """Issue 20 item 11: a scan the device refused left a header-only file that blocked the
    corrected rerun until deleted by hand. A file that holds no profile is nothing to resume: its
    bytes go to ``<file>.replaced-1`` and the new scan starts in its place; with a profile in it,
    the mismatch is refused as before."""
    p = tmp_path / "h.ulsraw"
    RawCaptureWriter.create(p, header(n=99)).close()            # refused scan: header and events only
    old = p.read_bytes()
    w = RawCaptureWriter.resume(p, expect=header())
    assert w.resumed is None and w.replaced_sidecar == tmp_path / "h.ulsraw.replaced-1"
    assert w.replaced_sidecar.read_bytes() == old
    w.append(stripe(0))
    w.close()
    assert read_header(p).plan == header().plan and [r.index for r in iter_profiles(p)] == [0]
    assert any(e["kind"] == "restart" for e in summarize(p).events)
    with pytest.raises(HeaderMismatchError, match="scan_plan.n_profiles"):
        RawCaptureWriter.resume(p, expect=header(n=99))          # now it holds a profile


def test_header_mismatch_is_refused_with_the_differences(tmp_path):
    p = tmp_path / "m.ulsraw"
    w = RawCaptureWriter.create(p, header())
    w.append(stripe(0))                                   # a profile: the file holds a capture
    w.close()
    with pytest.raises(HeaderMismatchError, match="device.serial_number") as ei:
        RawCaptureWriter.resume(p, expect=header(serial="ULS100-OTHER"))
    assert ei.value.differences == {"device.serial_number": ("ULS100-SIM-0001", "ULS100-OTHER")}
    with pytest.raises(HeaderMismatchError, match="calibration_checksum"):
        RawCaptureWriter.resume(p, expect=header(checksum="4" * 64))
    with pytest.raises(HeaderMismatchError, match="scan_plan.n_profiles"):
        RawCaptureWriter.resume(p, expect=header(n=99))
    # water, time and host may differ between sessions of one capture; the resume event records them
    other = CaptureHeader("ULS100-SIM-0001", "uls100", CAL, 14.5, 30.0, header().plan, rows_per_profile=24)
    w = RawCaptureWriter.resume(p, expect=other)
    w.close()
    ev = summarize(p).events[-1]
    assert ev["kind"] == "resume" and ev["data"]["water"] == {"temperature_c": 14.5, "salinity_psu": 30.0}


# ----------------------------------------------------------------------------- damage
def test_mid_file_corruption_is_reported_and_skipped(tmp_path, no_fsync):
    p = tmp_path / "k.ulsraw"
    recs = [stripe(i) for i in range(10)]
    ends = ends_after_each_append(p, header(10), recs)
    b = bytearray(p.read_bytes())
    b[ends[3] + 60] ^= 0x10                        # payload of profile 3
    b[ends[6] + 9] ^= 0x01                         # length field of profile 6 (header CRC)
    b[ends[8]:ends[8] + 4] = b"\0\0\0\0"           # sync marker of profile 8
    p.write_bytes(bytes(b))
    with pytest.warns(CaptureDamageWarning, match="damaged bytes"):
        stream = iter_profiles(p, chunk_profiles=4)
        got = [r for c in stream for r in c]
    assert [r.index for r in got] == [0, 1, 2, 4, 5, 7, 9]
    assert all(r.same_as(recs[r.index]) for r in got)
    s = stream.summary
    assert [(d.offset, d.nbytes, d.reason) for d in s.damaged] == [
        (ends[3], ends[4] - ends[3], "payload_crc"), (ends[6], ends[7] - ends[6], "header_crc"),
        (ends[8], ends[9] - ends[8], "bad_sync")]
    assert s.torn_bytes == 0 and not s.intact
    assert summarize(p).gaps == [3, 6, 8]
    # a resumed capture keeps the damaged bytes where they are and accepts the lost profiles again
    w = RawCaptureWriter.resume(p, expect=header(10))
    assert w.missing() == [3, 6, 8] and w.next_index == 10
    for i in w.missing():
        w.append(recs[i])
    w.finish()
    with pytest.warns(CaptureDamageWarning):
        got = sorted(iter_profiles(p), key=lambda r: r.index)
    assert len(got) == 10 and all(a.same_as(b) for a, b in zip(got, recs))
    assert summarize(p).complete


def test_zeroed_region_and_unknown_records_and_duplicates(tmp_path, no_fsync):
    p = tmp_path / "z.ulsraw"
    recs = [stripe(i) for i in range(6)]
    ends = ends_after_each_append(p, header(6), recs)
    b = bytearray(p.read_bytes())
    b[ends[1] + 10:ends[3] - 10] = bytes(ends[3] - ends[1] - 20)       # blocks lost in a power cut
    dup = bytes(b[ends[4]:ends[5]])                                      # profile 4 stored twice
    unknown = rawfile._frame(77, b"from a newer writer")
    p.write_bytes(bytes(b) + dup + unknown)
    with pytest.warns(CaptureDamageWarning):
        stream = iter_profiles(p)
        got = list(stream)
    assert [r.index for r in got] == [0, 3, 4, 5]
    s = stream.summary
    assert len(s.damaged) == 1 and s.damaged[0].offset == ends[1] and s.damaged[0].nbytes == ends[3] - ends[1]
    assert s.duplicates == [4] and s.unknown_records == 1 and s.gaps == [1, 2]


def test_damaged_header_still_yields_the_profiles_but_cannot_be_resumed(tmp_path, no_fsync):
    p = tmp_path / "h.ulsraw"
    recs = [stripe(i) for i in range(3)]
    ends = ends_after_each_append(p, header(3), recs)
    b = bytearray(p.read_bytes())
    b[ends[0] - 8] ^= 0xFF
    p.write_bytes(bytes(b))
    with pytest.raises(RawCaptureFormatError, match="no intact header"):
        read_header(p)
    with pytest.warns(CaptureDamageWarning):
        stream = iter_profiles(p)
        got = list(stream)
    assert len(got) == 3 and stream.header is None
    with pytest.raises(RawCaptureFormatError, match="cannot be resumed"):
        RawCaptureWriter.resume(p, expect=header(3))


# ----------------------------------------------------------------------------- durability
@pytest.fixture
def fsyncs(monkeypatch):
    """Record every fsync of a regular file: (fd, file size at that moment)."""
    calls = []
    real = os.fsync

    def spy(fd):
        st = os.fstat(fd)
        if stat.S_ISREG(st.st_mode):
            calls.append(st.st_size)
        real(fd)

    monkeypatch.setattr(os, "fsync", spy)
    return calls


def test_fsync_policies_are_honoured(tmp_path, fsyncs, monkeypatch):
    recs = [stripe(i) for i in range(25)]
    ends = ends_after_each_append(tmp_path / "every.ulsraw", header(25), recs, fsync="every")
    assert fsyncs == ends + [ends[-1]]                        # header, every record, close
    fsyncs.clear()
    ends = ends_after_each_append(tmp_path / "never.ulsraw", header(25), recs, fsync="never")
    assert fsyncs == [ends[0], ends[-1]]                      # header and close only
    fsyncs.clear()
    ends = ends_after_each_append(tmp_path / "n10.ulsraw", header(25), recs, fsync="interval", fsync_every=10,
                                  fsync_interval_s=None)
    assert fsyncs == [ends[0], ends[10], ends[20], ends[25]]
    fsyncs.clear()
    clock = [0.0]
    monkeypatch.setattr(rawfile.writer, "_clock", lambda: clock[0])   # the writer's clock
    w = RawCaptureWriter.create(tmp_path / "t.ulsraw", header(25), fsync="interval", fsync_every=None,
                                fsync_interval_s=1.0)
    sizes = []
    for k, r in enumerate(recs[:8]):
        clock[0] = 0.3 * (k + 1)                              # one profile every 0.3 s
        w.append(r)
        sizes.append(w.path.stat().st_size)
    assert fsyncs[1:] == [sizes[3], sizes[7]]                 # at 1.2 s and 2.4 s
    w.add_event("note", "events are synced at once")
    assert len(fsyncs) == 4
    w.close()


@pytest.mark.parametrize("policy", [dict(fsync="every"), dict(fsync="interval", fsync_every=4, fsync_interval_s=None),
                                    dict(fsync="never")])
def test_a_power_cut_loses_only_records_not_yet_fsynced(tmp_path, fsyncs, policy):
    """Simulate the cut at every moment: the disk holds the last fsynced size, then anything
    (zeros, garbage or part of the unsynced bytes). The reader always returns at least every
    record that was fsynced, and never anything but intact records."""
    recs = [stripe(i) for i in range(10)]
    p = tmp_path / "p.ulsraw"
    w = RawCaptureWriter.create(p, header(10), **policy)
    durable_after = []                                        # synced size after each append
    for r in recs:
        w.append(r)
        durable_after.append(fsyncs[-1])
    data = p.read_bytes()
    w.close()
    ends = [e for e in ends_after_each_append(tmp_path / "ref.ulsraw", header(10), recs)][1:]
    rng = np.random.default_rng(3)
    for k, synced in enumerate(durable_after):
        must = sum(e <= synced for e in ends)
        for tail in (b"", bytes(300), rng.integers(0, 256, 300).astype(np.uint8).tobytes(),
                     data[synced:synced + 150]):
            q = tmp_path / "cut.ulsraw"
            q.write_bytes(data[:synced] + tail)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", CaptureDamageWarning)
                got = list(iter_profiles(q))
            assert [r.index for r in got][:must] == list(range(must))
            assert all(r.same_as(recs[r.index]) for r in got)
        if policy["fsync"] == "every":
            assert must == k + 1


def test_two_captures_in_one_file_are_refused_not_merged(tmp_path):
    """`cat a.ulsraw b.ulsraw > ab.ulsraw` (even from two devices) is not one scan."""
    a, b = tmp_path / "a.ulsraw", tmp_path / "b.ulsraw"
    with RawCaptureWriter.create(a, header()) as w:
        for i in range(3):
            w.append(stripe(i))
    with RawCaptureWriter.create(b, header(serial="ULS100-SIM-0002", checksum="4" * 64)) as w:
        for i in range(3):
            w.append(stripe(i, seed=1))
    ab = tmp_path / "ab.ulsraw"
    ab.write_bytes(a.read_bytes() + b.read_bytes())
    with pytest.raises(RawCaptureFormatError, match=r"two captures in one file.*ULS100-SIM-0002.*split the file at "
                                                    rf"byte {a.stat().st_size}"):
        list(iter_profiles(ab))
    with pytest.raises(RawCaptureFormatError, match="two captures"):
        RawCaptureWriter.resume(ab)
    # a capture without a calibration checksum (allowed) gets the same typed error, not a TypeError
    c = tmp_path / "c.ulsraw"
    with RawCaptureWriter.create(c, header(checksum=None)) as w:
        w.append(stripe(0))
    cb = tmp_path / "cb.ulsraw"
    cb.write_bytes(c.read_bytes() + b.read_bytes())
    with pytest.raises(RawCaptureFormatError, match=r"two captures in one file.*calibration none"):
        list(iter_profiles(cb))
