"""Profile compression: exact round trip after quantisation, quantisation error, size, corruption."""

import numpy as np
import pytest

from ulscal.errors import OutOfRangeError
from ulscal.protocol.compress import (FIXED_WIDTH_BYTES_PER_ROW, PEAK_STEP_DN, PROFILE_HEADER_BYTES, U_LIMIT_PX,
                                      U_STEP_PX, decode_profile, encode_profile, quantize_profile)
from ulscal.protocol.errors import CorruptProfileError
from ulscal.protocol.profile import EDGE, SATURATED, VALID, WIDE, ProfileRecord
from ulscal.protocol.testing import synthetic_profile


def rec(u, pk, q, **kw):
    args = dict(index=3, step=-17, direction=1, timestamp_us=10**12, exposure_us=4000.0)
    args.update(kw)
    return ProfileRecord(u_px=np.asarray(u, float), peak_dn=np.asarray(pk, float), quality=np.asarray(q, np.uint8),
                         **args)


def assert_round_trip(r):
    q = quantize_profile(r)
    b = encode_profile(r)
    d = decode_profile(b)
    assert d.same_as(q)
    assert encode_profile(d) == b           # canonical: the decoded record encodes to the same bytes
    assert quantize_profile(q).same_as(q)   # idempotent
    return b


def test_random_profiles_round_trip_exactly():
    rng = np.random.default_rng(0)
    for k in range(300):
        H = int(rng.choice([1, 2, 16, 582, 1024, 3000]))
        u = rng.uniform(-0.5, 2000, H) if k % 3 == 0 else 300 + np.cumsum(rng.normal(0, 0.3, H))
        pk = rng.uniform(-50, 70000, H) if k % 5 == 0 else np.round(rng.uniform(0, 255, H))
        q = rng.integers(0, 64, H).astype(np.uint8) if k % 2 else (rng.random(H) < 0.9).astype(np.uint8)
        r = rec(u, pk, q, index=int(rng.integers(0, 2**32)), step=int(rng.integers(-2**31, 2**31)),
                direction=int(rng.choice([-1, 1])), timestamp_us=int(rng.integers(0, 2**63)),
                exposure_us=float(rng.uniform(0, 1e6)))
        assert_round_trip(r)


def test_realistic_profiles_round_trip():
    rng = np.random.default_rng(1)
    for k in range(200):
        assert_round_trip(synthetic_profile(rng, noise_px=rng.uniform(0.1, 0.3), n_gaps=int(rng.integers(0, 8)),
                                            index=k))


@pytest.mark.parametrize("case", ["all_invalid", "all_valid", "empty", "one_row", "edges", "jumps", "flags_only"])
def test_special_profiles(case):
    H = 582
    if case == "all_invalid":
        r = rec(np.full(H, 123.4), np.full(H, 9.0), np.zeros(H))   # values on invalid rows are dropped
        q = quantize_profile(r)
        assert not q.u_px.any() and not q.peak_dn.any()
        assert len(encode_profile(r)) == PROFILE_HEADER_BYTES + 1 + 1 + 2   # n_runs, value, run (582 -> 2 bytes)
    elif case == "all_valid":
        r = rec(np.linspace(10, 700, H), np.full(H, 200.0), np.ones(H))
    elif case == "empty":
        r = rec([], [], [])
        assert len(encode_profile(r)) == PROFILE_HEADER_BYTES + 1
    elif case == "one_row":
        r = rec([0.0], [0.0], [VALID])
    elif case == "edges":
        r = rec([-U_LIMIT_PX, U_LIMIT_PX, -0.5, 751.5, 0.0], [-2**24, 2**24, 0, 4095, 255], np.ones(5),
                index=2**32 - 1, step=-2**31, direction=-1, timestamp_us=2**64 - 1, exposure_us=3.4e38)
    elif case == "jumps":
        u = np.tile([0.0, 1279.0], H // 2) + np.arange(H) / 64
        r = rec(u, np.tile([0.0, 4095.0], H // 2), np.ones(H))
    else:
        r = rec(np.zeros(H), np.zeros(H), np.tile(np.array([0, WIDE, EDGE, SATURATED], np.uint8), H // 4 + 1)[:H])
    assert_round_trip(r)


def test_quantisation_error_is_bounded_and_has_the_stated_rms():
    rng = np.random.default_rng(2)
    u = rng.uniform(0, 752, (4, 50_000))
    pk = rng.uniform(0, 255, (4, 50_000))
    qs = [quantize_profile(rec(u[k], pk[k], np.ones(u.shape[1]))) for k in range(4)]
    err_u = np.concatenate([q.u_px for q in qs]) - u.ravel()
    err_p = np.concatenate([q.peak_dn for q in qs]) - pk.ravel()
    assert np.abs(err_u).max() <= U_STEP_PX / 2
    assert np.abs(err_p).max() <= PEAK_STEP_DN / 2
    # uniform quantiser: RMS = step / sqrt(12)  (0.0045 px for 1/64 px)
    assert np.sqrt(np.mean(err_u**2)) == pytest.approx(U_STEP_PX / np.sqrt(12), rel=0.01)
    assert np.sqrt(np.mean(err_p**2)) == pytest.approx(PEAK_STEP_DN / np.sqrt(12), rel=0.01)
    # integer peaks (every ADC) are lossless; exposure becomes the nearest binary32
    r2 = rec(np.zeros(3), [17.0, 250.0, 3.0], [1, 1, 1], exposure_us=4000.1)
    q2 = quantize_profile(r2)
    assert np.array_equal(q2.peak_dn, r2.peak_dn)
    assert q2.exposure_us == float(np.float32(4000.1)) and q2.exposure_us != 4000.1
    # the input is not modified
    r3 = rec(u[0], pk[0], np.ones(u.shape[1]))
    quantize_profile(r3)
    assert np.array_equal(r3.u_px, u[0])


def test_size_on_realistic_profiles_beats_fixed_width_by_3x():
    # size is a property of the encoding, measured in benchmarks/protocol.py; this guards it
    rng = np.random.default_rng(3)
    n_bytes = n_valid = 0
    for k in range(100):
        r = synthetic_profile(rng, noise_px=0.3)
        n_bytes += len(encode_profile(r))
        n_valid += int(r.valid.sum())
    per_point = n_bytes / n_valid
    assert per_point < FIXED_WIDTH_BYTES_PER_ROW / 2.9, per_point
    assert per_point > 1.5   # two varints per valid row at the least; a smaller figure means a broken test


@pytest.mark.parametrize("bad", [
    dict(u=[np.nan], q=[VALID]), dict(u=[np.inf], q=[VALID]), dict(u=[U_LIMIT_PX + 1], q=[VALID]),
    dict(pk=[2.0**24 + 1], q=[VALID]), dict(pk=[np.nan], q=[VALID]),
    dict(index=-1), dict(index=2**32), dict(step=2**31), dict(timestamp_us=-5), dict(timestamp_us=2**64),
    dict(exposure_us=-1.0), dict(exposure_us=np.inf), dict(exposure_us=1e39), dict(index=1.5),
])
def test_values_the_wire_cannot_carry_are_refused(bad):
    u = bad.pop("u", [1.0])
    pk = bad.pop("pk", [1.0])
    q = bad.pop("q", [VALID])
    with pytest.raises(OutOfRangeError):
        encode_profile(rec(u, pk, q, **bad))


def test_nan_on_an_invalid_row_is_fine():
    r = rec([np.nan, 5.0], [np.nan, 7.0], [0, VALID])
    q = quantize_profile(r)
    assert np.array_equal(q.u_px, [0.0, 5.0]) and np.array_equal(q.peak_dn, [0.0, 7.0])
    assert_round_trip(r)


def test_too_many_rows_refused():
    with pytest.raises(OutOfRangeError, match="65535"):
        encode_profile(rec(np.zeros(65536), np.zeros(65536), np.zeros(65536)))


def test_truncation_and_trailing_bytes_are_typed_errors():
    rng = np.random.default_rng(4)
    b = encode_profile(synthetic_profile(rng, n_rows=120))
    for n in range(len(b)):
        with pytest.raises(CorruptProfileError):
            decode_profile(b[:n])
    for extra in (b"\x00", b"\x01", b"\x7f\x7f"):
        with pytest.raises(CorruptProfileError):
            decode_profile(b + extra)


def test_structural_corruptions_are_typed_errors():
    base = rec([10.0, 11.0, 0.0, 12.0], [5.0, 6.0, 0.0, 7.0], [VALID, VALID, 0, VALID])
    b = bytearray(encode_profile(base))
    h = PROFILE_HEADER_BYTES
    # header: direction 0, exposure NaN
    d = bytearray(b)
    d[8] = 0
    x = bytearray(b)
    x[17:21] = np.array([np.nan], np.float32).tobytes()
    # varints: n_runs = 0 / too many, runs not summing, equal adjacent runs, overlong, 6-byte varint
    runs = bytearray(b[:h]) + bytes([3, 1, 2, 0, 1, 1, 2])            # runs 2+1+2 = 5 != 4
    adj = bytearray(b[:h]) + bytes([3, 1, 1, 1, 1, 0, 1, 1, 1]) + bytes(b[h + 7:])  # 1,1 adjacent equal values
    over = bytearray(b[:h]) + bytes([0x83, 0x00]) + bytes(b[h + 1:])
    long_ = bytearray(b[:h]) + bytes([0x80] * 5 + [0x01]) + bytes(b[h + 1:])
    nruns0 = bytearray(b[:h]) + bytes([0])
    for bad in (d, x, runs, adj, over, long_, nruns0):
        with pytest.raises(CorruptProfileError):
            decode_profile(bytes(bad))
    assert decode_profile(bytes(b)).same_as(quantize_profile(base))


def test_random_corruption_gives_a_typed_error_or_a_well_formed_record():
    # without the frame CRC a value flip can stay in range; what must never happen is any other
    # exception or a record that breaks its own invariants
    rng = np.random.default_rng(5)
    b0 = encode_profile(synthetic_profile(rng, n_rows=200))
    n_err = 0
    for _ in range(3000):
        b = bytearray(b0)
        op = rng.integers(0, 3)
        p = int(rng.integers(0, len(b)))
        if op == 0:
            b[p] ^= 1 << int(rng.integers(0, 8))
        elif op == 1:
            del b[p]
        else:
            b[p:p] = rng.integers(0, 256, int(rng.integers(1, 6))).astype(np.uint8).tobytes()
        try:
            r = decode_profile(bytes(b))
        except CorruptProfileError:
            n_err += 1
            continue
        assert r.u_px.shape == r.peak_dn.shape == r.quality.shape == (r.n_rows,)
        assert np.all(np.isfinite(r.u_px)) and np.all(r.u_px[~r.valid] == 0)
        assert encode_profile(r) == bytes(b)   # anything accepted is a canonical encoding
    assert n_err > 1500   # most corruptions are caught structurally (deletions / insertions nearly always)
