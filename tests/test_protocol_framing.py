"""Frame layer: COBS, CRC-32, header, and the streaming decoder's failure modes and bounds."""

import zlib

import numpy as np
import pytest

from ulscal.protocol.errors import FieldError, FramingError
from ulscal.protocol.framing import (CRC_BYTES, HEADER_BYTES, MIN_FRAME_BYTES, BadFrame, BadFrameKind, Frame,
                                     FrameDecoder, cobs_decode, cobs_encode, decode_frame, encode_frame,
                                     max_wire_bytes, wire_time_s)
from ulscal.protocol.table import MAX_FRAME_BYTES, PROTOCOL_MAJOR, VERSION_BYTE


def reference_cobs(data: bytes) -> bytes:
    """Byte-by-byte transcription of the reference C encoder (Cheshire & Baker; Wikipedia)."""
    out = bytearray([0])
    code_i, code = 0, 1
    for k, b in enumerate(data):
        remaining = len(data) - k - 1
        if b:
            out.append(b)
            code += 1
        if not b or code == 0xFF:
            out[code_i] = code
            code = 1
            code_i = len(out)
            if not b or remaining:
                out.append(0)
    if code_i < len(out):
        out[code_i] = code
    return bytes(out)


# ----------------------------------------------------------------------------- COBS
@pytest.mark.parametrize("data, enc", [
    (b"", b"\x01"),
    (b"\x00", b"\x01\x01"),
    (b"\x00\x00", b"\x01\x01\x01"),
    (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
    (b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44"),
    (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
    (bytes(range(1, 255)), b"\xff" + bytes(range(1, 255))),            # 254 non-zero: no trailing code
    (bytes(range(0, 255)), b"\x01\xff" + bytes(range(1, 255))),
    (bytes(range(1, 256)), b"\xff" + bytes(range(1, 255)) + b"\x02\xff"),  # 255 non-zero
    (bytes(range(2, 256)) + b"\x00", b"\xff" + bytes(range(2, 256)) + b"\x01\x01"),
    (bytes(range(3, 256)) + b"\x00\x01", b"\xfe" + bytes(range(3, 256)) + b"\x02\x01"),
])
def test_cobs_known_encodings(data, enc):
    # the published examples (Wikipedia "Consistent Overhead Byte Stuffing", examples 1-11)
    assert cobs_encode(data) == enc
    assert cobs_decode(enc) == data


def test_cobs_matches_reference_encoder_and_round_trips():
    rng = np.random.default_rng(0)
    cases = [bytes(n) for n in (0, 1, 253, 254, 255, 508, 1000)]                       # all zeros
    cases += [bytes([7]) * n for n in (1, 253, 254, 255, 256, 507, 508, 509, 2000)]   # non-zero runs
    cases += [bytes([5]) * 254 + b"\x00", b"\x00" + bytes([5]) * 254, bytes([9]) * 254 + b"\x00" + bytes([9]) * 254]
    for _ in range(300):
        n = int(rng.integers(0, 1200))
        p_zero = rng.choice([0.0, 0.002, 0.05, 0.5, 1.0])
        b = rng.integers(1, 256, n).astype(np.uint8)
        b[rng.random(n) < p_zero] = 0
        cases.append(b.tobytes())
    for data in cases:
        enc = cobs_encode(data)
        assert enc == reference_cobs(data), len(data)
        assert b"\x00" not in enc
        assert len(enc) <= len(data) + 1 + len(data) // 254
        assert cobs_decode(enc) == data


@pytest.mark.parametrize("bad", [b"", b"\x05\x11\x22", b"\x02\x11\x00\x01", b"\xff\x01"])
def test_cobs_decode_rejects_bad_blocks(bad):
    with pytest.raises(FramingError) as e:
        cobs_decode(bad)
    assert e.value.kind == "cobs"


# ----------------------------------------------------------------------------- frames
def test_crc_is_crc32_iso_hdlc_and_covers_header_and_body():
    assert zlib.crc32(b"123456789") == 0xCBF43926
    f = Frame(VERSION_BYTE, 0, 3, 0x05, 0x1234, 0, b"\x01\x02\x03\x04")
    raw = f.pack()
    assert len(raw) == HEADER_BYTES + 4 + CRC_BYTES == 15
    assert raw[:HEADER_BYTES] == bytes([VERSION_BYTE, 0, 3, 0x05, 0x34, 0x12, 0])
    assert int.from_bytes(raw[-4:], "little") == zlib.crc32(raw[:-4])
    wire = encode_frame(f)
    assert wire[0] == 0 and wire[-1] == 0 and b"\x00" not in wire[1:-1]
    assert decode_frame(wire) == f
    assert decode_frame(wire[1:-1]) == f          # delimiters optional for the one-shot decoder


def test_frame_header_values_are_checked():
    for kw in ({"src": 256}, {"dst": -1}, {"seq": 65536}, {"flags": 300}, {"msg_id": 1.0}, {"seq": True}):
        args = dict(version=VERSION_BYTE, src=0, dst=1, msg_id=1, seq=0, flags=0, body=b"")
        args.update(kw)
        with pytest.raises(FieldError, match=list(kw)[0]):
            encode_frame(Frame(**args))


def test_encoder_refuses_a_frame_over_the_maximum():
    ok = Frame(VERSION_BYTE, 0, 1, 1, 0, 0, bytes(MAX_FRAME_BYTES - MIN_FRAME_BYTES))
    assert decode_frame(encode_frame(ok)) == ok
    with pytest.raises(FramingError) as e:
        encode_frame(Frame(VERSION_BYTE, 0, 1, 1, 0, 0, bytes(MAX_FRAME_BYTES - MIN_FRAME_BYTES + 1)))
    assert e.value.kind == "too_long"


def test_one_shot_decoder_failure_kinds():
    good = encode_frame(Frame(VERSION_BYTE, 0, 1, 9, 77, 0, b"abc"))
    raw = bytearray(Frame(VERSION_BYTE, 0, 1, 9, 77, 0, b"abc").pack())
    raw[HEADER_BYTES] ^= 0x40
    cases = {
        "crc": cobs_encode(bytes(raw)),
        "too_short": cobs_encode(raw[:MIN_FRAME_BYTES - 1]),
        "cobs": b"\xf0" + good[2:-1],
        "bad_version": encode_frame(Frame(((PROTOCOL_MAJOR + 1) & 15) << 4, 0, 1, 9, 77, 0, b"")),
        "too_long": b"\x01" * (max_wire_bytes() + 1),
    }
    for kind, wire in cases.items():
        with pytest.raises(FramingError) as e:
            decode_frame(wire)
        assert e.value.kind == kind, (kind, str(e.value))
    with pytest.raises(FramingError) as e:
        decode_frame(good + good)            # two frames are not one
    assert e.value.kind == "cobs"


def test_wire_time():
    # 10 bits per character: 11520 characters per second at 115200 baud
    assert wire_time_s(11520, 115200) == pytest.approx(1.0)


# ----------------------------------------------------------------------------- streaming
def _frames(n, rng, body_max=300):
    out = []
    for k in range(n):
        body = rng.integers(0, 256, int(rng.integers(0, body_max))).astype(np.uint8).tobytes()
        out.append(Frame(VERSION_BYTE, 1, 0, 0xA0, (65530 + k) % 65536, 0, body))
    return out


def test_stream_decodes_any_chunking():
    rng = np.random.default_rng(1)
    frames = _frames(60, rng)
    stream = b"".join(encode_frame(f) for f in frames)
    for chunking in ("bytes", "random", "whole"):
        dec = FrameDecoder()
        got = []
        if chunking == "bytes":
            for i in range(len(stream)):
                got += dec.feed(stream[i:i + 1])
        elif chunking == "random":
            i = 0
            while i < len(stream):
                k = int(rng.integers(1, 700))
                got += dec.feed(stream[i:i + k])
                i += k
        else:
            got = dec.feed(stream)
        assert got == frames, chunking
        assert dec.counters.frames == 60 and dec.counters.bad_frames == 0 and dec.counters.bytes == len(stream)
        assert dec.pending_bytes == 0


def test_stream_reports_each_bad_kind_and_keeps_going():
    rng = np.random.default_rng(2)
    good = _frames(6, rng, 50)
    w = [encode_frame(f) for f in good]
    crc_bad = bytearray(w[1])
    crc_bad[5] ^= 0x01
    short = b"\x00" + cobs_encode(b"\x10\x00\x01") + b"\x00"
    cobs_bad = b"\x00\xfe\x11\x22\x00"
    version = encode_frame(Frame(((PROTOCOL_MAJOR + 2) & 15) << 4, 3, 0, 1, 9, 0, b""))
    stream = w[0] + bytes(crc_bad) + w[2] + short + cobs_bad + version + w[3] + b"\x00\x00\x00" + w[4]
    dec = FrameDecoder()
    out = dec.feed(stream)
    kinds = [x.kind.value if isinstance(x, BadFrame) else x for x in out]
    assert kinds == [good[0], "crc", good[2], "too_short", "cobs", "bad_version", good[3], good[4]]
    bv = out[5]
    assert bv.frame is not None and bv.frame.src == 3 and bv.frame.major == (PROTOCOL_MAJOR + 2) & 15
    assert "protocol" in bv.detail
    c = dec.counters
    assert (c.crc, c.too_short, c.cobs, c.bad_version, c.frames, c.bad_frames) == (1, 1, 1, 1, 4, 4)
    # each event's offset is the delimiter that ended it
    for item in out:
        if isinstance(item, BadFrame):
            assert stream[item.offset] == 0


def test_garbage_flood_is_bounded_and_reported_once():
    rng = np.random.default_rng(3)
    flood = rng.integers(1, 256, 3_000_000).astype(np.uint8).tobytes()   # no delimiter at all
    f = _frames(1, rng)[0]
    dec = FrameDecoder()
    out = []
    limit = max_wire_bytes()
    for i in range(0, len(flood), 65536):
        out += dec.feed(flood[i:i + 65536])
        assert dec.pending_bytes <= limit
    out += dec.feed(encode_frame(f))
    assert [x.kind for x in out[:-1]] == [BadFrameKind.TOO_LONG] and out[-1] == f
    assert dec.counters.too_long == 1 and dec.pending_bytes == 0
    # a single oversized segment in one feed
    dec2 = FrameDecoder()
    out2 = dec2.feed(b"\x00" + flood[:limit + 10] + encode_frame(f))
    assert [getattr(x, "kind", x) for x in out2] == [BadFrameKind.TOO_LONG, f]


def test_random_garbage_never_raises_or_yields_frames():
    rng = np.random.default_rng(4)
    dec = FrameDecoder()
    n_zero = 0
    for _ in range(200):
        chunk = rng.integers(0, 256, int(rng.integers(1, 5000))).astype(np.uint8)
        chunk[rng.random(chunk.size) < rng.choice([0.0, 0.01, 0.3])] = 0
        n_zero += int(np.count_nonzero(chunk == 0))
        out = dec.feed(chunk.tobytes())
        assert all(isinstance(x, BadFrame) for x in out)
    # bounded work: at most one event per delimiter plus one per flood
    assert dec.counters.bad_frames <= n_zero + 200
    assert dec.counters.frames == 0


def test_address_filter_drops_frames_for_others():
    host = FrameDecoder(address=0)
    to_host = Frame(VERSION_BYTE, 1, 0, 0xF0, 1, 0, b"")
    echo = Frame(VERSION_BYTE, 0, 1, 0x09, 1, 0, b"")       # the host's own command echoed on 2-wire RS-485
    bcast = Frame(VERSION_BYTE, 0, 255, 0x08, 2, 0, b"")
    assert host.feed(encode_frame(echo) + encode_frame(to_host)) == [to_host]
    assert host.counters.not_addressed == 1
    dev2 = FrameDecoder(address=2)
    assert dev2.feed(encode_frame(echo) + encode_frame(bcast)) == [bcast]


def test_reset_drops_the_partial_frame():
    f = Frame(VERSION_BYTE, 1, 0, 0xF0, 1, 0, b"xyz")
    w = encode_frame(f)
    dec = FrameDecoder()
    dec.feed(w[:-3])
    assert dec.pending_bytes > 0
    dec.reset()
    assert dec.pending_bytes == 0
    assert dec.feed(w) == [f]
