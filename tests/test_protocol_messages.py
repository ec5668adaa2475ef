"""Message codec built from the table: round trip of every message type, typed errors, versions."""

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from ulscal.errors import UlscalError
from ulscal.protocol import (AddressError, BadFrame, BadFrameKind, DeviceState, ErrorCode, FieldError, FrameFlag,
                             FramingError, Message, MessageDecoder, MessageTableError, UnknownMessageError,
                             decode_message, encode_message, message_spec)
from ulscal.protocol.compress import quantize_profile
from ulscal.protocol.framing import Frame, encode_frame
from ulscal.protocol.profile import ProfileRecord
from ulscal.protocol.table import (BROADCAST_ADDRESS, PROTOCOL_MINOR, TABLE, TABLE_PATH, VERSION_BYTE, MessageTable,
                                   load_table)
from ulscal.protocol.testing import synthetic_profile

ROOT = Path(__file__).resolve().parents[1]
INT_RANGES = {"u8": (0, 255), "u16": (0, 65535), "u32": (0, 2**32 - 1), "u64": (0, 2**64 - 1), "i8": (-128, 127),
              "i16": (-2**15, 2**15 - 1), "i32": (-2**31, 2**31 - 1), "i64": (-2**63, 2**63 - 1)}


def random_value(f, rng):
    t = f.type
    if f.enum:
        return int(rng.choice(list(TABLE.enums[f.enum].values())))
    if t in INT_RANGES:
        lo, hi = INT_RANGES[t]
        mid = int(rng.integers(lo, hi, endpoint=True)) if hi < 2**63 else int(rng.integers(0, 2**62)) * 3
        return [lo, hi, mid][int(rng.integers(0, 3))]
    if t == "bool":
        return bool(rng.integers(0, 2))
    if t == "f32":
        return float(np.float32(rng.normal(0, 1e3)))
    if t == "f64":
        return float(rng.normal(0, 1e6))
    if t == "str":
        alphabet = "abcXYZ019 -_.µ°Δ漢"
        s = "".join(rng.choice(list(alphabet), int(rng.integers(0, 60))))
        return s
    if t == "bytes":
        n = int(rng.choice([0, 1, 253, 254, 255, 1024]))
        b = rng.integers(0, 256, n).astype(np.uint8)
        b[rng.random(n) < 0.3] = 0
        return b.tobytes()
    if t == "profile":
        return quantize_profile(synthetic_profile(rng, n_rows=int(rng.choice([0, 5, 582])) or 1,
                                                  index=int(rng.integers(0, 2**32))))
    raise AssertionError(t)


def addresses(spec, rng):
    if spec.from_host:
        dst = BROADCAST_ADDRESS if spec.broadcast and rng.random() < 0.3 else int(rng.integers(1, 248))
        return 0, dst
    return int(rng.integers(1, 248)), 0


@pytest.mark.parametrize("spec", TABLE.messages, ids=lambda s: s.name)
def test_every_message_round_trips(spec):
    rng = np.random.default_rng(spec.msg_id)
    for _ in range(20):
        fields = {f.name: random_value(f, rng) for f in spec.fields}
        src, dst = addresses(spec, rng)
        seq = int(rng.integers(0, 65536))
        flags = int(rng.integers(0, 8))
        wire = encode_message(spec.name, fields, seq=seq, src=src, dst=dst, flags=flags)
        assert wire == encode_message(spec.msg_id, fields, seq=seq, src=src, dst=dst, flags=flags)
        m = decode_message(wire)
        want = Message(spec.name, spec.msg_id, seq, src, dst, flags, fields)
        assert m.same_as(want), (m, want)
        assert encode_message(m.name, m.fields, seq=m.seq, src=m.src, dst=m.dst, flags=m.flags) == wire
        # and through the streaming decoder, cut in two
        dec = MessageDecoder()
        k = int(rng.integers(0, len(wire)))
        got = dec.feed(wire[:k]) + dec.feed(wire[k:])
        assert len(got) == 1 and got[0].same_as(want)


def test_profile_message_decodes_to_a_profile_record():
    rng = np.random.default_rng(7)
    r = synthetic_profile(rng, index=99, step=-300, direction=-1, timestamp_us=123, exposure_us=2500.0)
    m = decode_message(encode_message("profile", {"profile": r}, seq=1, src=1, dst=0, flags=FrameFlag.REPLAY))
    assert isinstance(m.profile, ProfileRecord) and m.profile.same_as(quantize_profile(r))
    assert m.flags & FrameFlag.REPLAY and m.profile.index == 99
    assert decode_message(encode_message("ack", {"request_seq": 1, "request_id": 7}, seq=2, src=1, dst=0)).profile is None


def test_table_copies_are_identical():
    canonical = ROOT / "firmware_protocol" / "messages.json"
    assert canonical.read_bytes() == TABLE_PATH.read_bytes(), \
        "ulscal/protocol/messages.json must be a byte-identical copy of firmware_protocol/messages.json"


def test_table_contents():
    names = set(TABLE.by_name)
    for need in ("identify", "identify_reply", "get_params", "set_params", "params", "laser", "move_to_step", "home",
                 "start_scan", "stop_scan", "get_status", "status", "capture_image", "image_info", "get_image_chunk",
                 "image_chunk", "cal_write", "cal_commit", "cal_read_info", "cal_info", "cal_read", "cal_chunk",
                 "retransmit_profile", "profile", "scan_done", "ack", "nak", "error"):
        assert need in names
    st = message_spec("status")
    assert st.field_names[:2] == ("request_seq", "state") and st.fields[1].enum == "state"
    assert set(message_spec("identify_reply").field_names) >= {"serial_number", "firmware_version", "protocol_major",
                                                               "protocol_minor", "device_profile"}
    assert set(message_spec("params").field_names) >= {"sector_start_step", "sector_end_step", "step_size_steps",
                                                        "exposure_us", "gain_db", "laser_power_pct", "baud"}
    # every reply to a command starts with request_seq
    for spec in TABLE.messages:
        for r in spec.replies:
            if r != "profile":
                assert message_spec(r).field_names[0] == "request_seq", r
    assert ErrorCode.PROFILE_NOT_HELD.value == 6 and DeviceState.SCANNING.value == 4
    assert FrameFlag.SYNC == 4


def _broken(mutate):
    doc = json.loads(TABLE_PATH.read_text())
    mutate(doc)
    return doc


@pytest.mark.parametrize("mutate, match", [
    (lambda d: d.update(schema="x"), "schema"),
    (lambda d: d["messages"][0].update(id=0x90), "0x01..0x7F"),
    (lambda d: d["messages"][1].update(id=1), "unique"),
    (lambda d: d["messages"][4]["fields"].append({"name": "x", "type": "u7"}), "unknown field type"),
    (lambda d: d["messages"][4]["fields"].append({"name": "step", "type": "u8"}), "duplicate"),
    (lambda d: d["messages"][0].update(replies=["nope"]), "reply"),
    (lambda d: d["frame"]["header"].reverse(), "header"),
    (lambda d: d["messages"][0].update(direction="sideways"), "direction"),
    (lambda d: d["messages"][4]["fields"].insert(0, {"name": "p", "type": "profile"}), "last field"),
    (lambda d: d.pop("enums"), "malformed"),
])
def test_malformed_tables_are_refused(mutate, match):
    with pytest.raises(MessageTableError, match=match):
        MessageTable(_broken(mutate), "test")


def test_missing_table_file(tmp_path):
    with pytest.raises(MessageTableError, match="not found"):
        load_table(tmp_path / "nope.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(MessageTableError, match="JSON"):
        load_table(tmp_path / "bad.json")


# ----------------------------------------------------------------------------- encode errors
GOOD_STATUS = {"request_seq": 1, "state": 1, "head_step": -5, "temperature_c": 20.5, "error_flags": 0,
               "laser_on": False, "next_profile_index": 0, "held_first_index": 0, "held_count": 0}


@pytest.mark.parametrize("change, match", [
    ({"state": 99}, "enum"),
    ({"head_step": 2**31}, "outside"),
    ({"head_step": 1.0}, "integer"),
    ({"head_step": True}, "integer"),
    ({"temperature_c": float("nan")}, "finite"),
    ({"temperature_c": 1e39}, "finite"),
    ({"temperature_c": "20"}, "number"),
    ({"laser_on": 2}, "bool"),
    ({"held_count": -1}, "outside"),
])
def test_field_type_mismatches_raise(change, match):
    with pytest.raises(FieldError, match=match) as e:
        encode_message("status", {**GOOD_STATUS, **change}, seq=0, src=1, dst=0)
    assert isinstance(e.value, UlscalError) and isinstance(e.value, ValueError)
    assert "status." in str(e.value)   # names the message and field


def test_missing_and_extra_fields_raise():
    f = dict(GOOD_STATUS)
    f.pop("state")
    with pytest.raises(FieldError, match=r"missing fields \['state'\]"):
        encode_message("status", f, seq=0, src=1, dst=0)
    with pytest.raises(FieldError, match=r"unexpected fields \['speed'\]"):
        encode_message("status", {**GOOD_STATUS, "speed": 1}, seq=0, src=1, dst=0)
    with pytest.raises(FieldError, match="mapping"):
        encode_message("status", [1, 2], seq=0, src=1, dst=0)
    with pytest.raises(FieldError, match="str"):
        encode_message("nak", {"request_seq": 0, "request_id": 1, "error_code": 3, "detail": b"x"}, seq=0, src=1, dst=0)
    with pytest.raises(FieldError, match="255"):
        encode_message("nak", {"request_seq": 0, "request_id": 1, "error_code": 3, "detail": "é" * 128}, seq=0, src=1,
                       dst=0)
    with pytest.raises(FieldError, match="ProfileRecord"):
        encode_message("profile", {"profile": b"raw"}, seq=0, src=1, dst=0)
    with pytest.raises(FieldError, match="65535"):
        encode_message("cal_write", {"chunk": 0, "n_chunks": 1, "total_bytes": 1, "data": bytes(70000)}, seq=0, src=0,
                       dst=1)


def test_unknown_messages_raise():
    for bad in ("reboot", 0x7E, 0, 300):
        with pytest.raises(UnknownMessageError):
            encode_message(bad, {}, seq=0, src=0, dst=1)
    with pytest.raises(UnknownMessageError, match="str or int"):
        message_spec(1.0)


@pytest.mark.parametrize("msg, fields, src, dst", [
    ("home", {}, 1, 2),              # a command not from the host
    ("home", {}, 0, 0),              # to the host
    ("home", {}, 0, 255),            # not broadcastable
    ("home", {}, 0, 250),            # reserved address
    ("ack", {"request_seq": 0, "request_id": 1}, 0, 0),      # a reply from the host
    ("ack", {"request_seq": 0, "request_id": 1}, 1, 2),      # a reply to another device
    ("ack", {"request_seq": 0, "request_id": 1}, 1, 256),
])
def test_address_rules(msg, fields, src, dst):
    with pytest.raises(AddressError):
        encode_message(msg, fields, seq=0, src=src, dst=dst)


def test_broadcast_allowed_only_where_the_table_says():
    assert decode_message(encode_message("stop_scan", {}, seq=0, src=0, dst=255)).dst == 255
    assert decode_message(encode_message("laser", {"on": False}, seq=0, src=0, dst=255)).fields == {"on": False}


def test_header_values_checked_on_encode():
    with pytest.raises(FieldError):
        encode_message("home", {}, seq=70000, src=0, dst=1)
    with pytest.raises(FieldError):
        encode_message("home", {}, seq=1, src=0, dst=1, flags=256)
    with pytest.raises(FieldError):
        encode_message("home", {}, seq="1", src=0, dst=1)


def test_too_long_message_is_refused():
    with pytest.raises(FramingError) as e:
        encode_message("cal_write", {"chunk": 0, "n_chunks": 1, "total_bytes": 1, "data": bytes(20000)}, seq=0, src=0,
                       dst=1)
    assert e.value.kind == "too_long"


# ----------------------------------------------------------------------------- decode errors
def test_one_shot_decode_raises_typed_errors():
    with pytest.raises(UnknownMessageError):
        decode_message(encode_frame(Frame(VERSION_BYTE, 0, 1, 0x7E, 0, 0, b"")))
    with pytest.raises(FieldError, match="ends inside"):
        decode_message(encode_frame(Frame(VERSION_BYTE, 0, 1, 0x05, 0, 0, b"\x01")))
    with pytest.raises(FieldError, match="after the last field"):
        decode_message(encode_frame(Frame(VERSION_BYTE, 0, 1, 0x06, 0, 0, b"\x01")))
    with pytest.raises(AddressError):
        decode_message(encode_frame(Frame(VERSION_BYTE, 2, 1, 0x06, 0, 0, b"")))
    with pytest.raises(FramingError) as e:
        decode_message(b"\x00\x05\x01\x02\x00")
    assert e.value.kind in ("cobs", "too_short")


def test_streaming_reports_message_layer_errors_and_continues():
    ok = encode_message("ack", {"request_seq": 3, "request_id": 5}, seq=10, src=1, dst=0)
    unknown = encode_frame(Frame(VERSION_BYTE, 1, 0, 0xEE, 11, 0, b""))
    bad_enum = encode_frame(Frame(VERSION_BYTE, 1, 0, 0xF1, 12, 0, b"\x03\x00\x05\xC8\x00"))   # error_code 200
    bad_bool = encode_frame(Frame(VERSION_BYTE, 1, 0, message_spec("status").msg_id, 13, 0,
                                  encode_message("status", GOOD_STATUS, seq=0, src=1, dst=0)[9:-1]))
    bad_profile = encode_frame(Frame(VERSION_BYTE, 1, 0, 0xA0, 14, 0, b"\x05\x00" + bytes(5)))
    bad_utf8 = encode_frame(Frame(VERSION_BYTE, 1, 0, 0xF1, 15, 0, b"\x03\x00\x05\x03\x02\xff\xfe"))
    bad_addr = encode_frame(Frame(VERSION_BYTE, 0, 0, 0xF0, 16, 0, b"\x03\x00\x05"))
    dec = MessageDecoder()
    out = dec.feed(unknown + ok + bad_enum + bad_bool + bad_profile + bad_utf8 + bad_addr + ok)
    kinds = [x.kind.value if isinstance(x, BadFrame) else x.name for x in out]
    assert kinds == ["unknown_message", "ack", "bad_body", "bad_body", "bad_body", "bad_body", "bad_address", "ack"]
    assert all(x.frame is not None for x in out if isinstance(x, BadFrame))
    c = dec.counters
    assert (c.unknown_message, c.bad_body, c.bad_address, c.messages) == (1, 4, 1, 2)
    assert out[0].kind is BadFrameKind.UNKNOWN_MESSAGE and "0xEE" in out[0].detail


def test_newer_minor_may_append_fields_older_may_not():
    body = encode_message("ack", {"request_seq": 3, "request_id": 5}, seq=10, src=1, dst=0)
    newer = Frame(VERSION_BYTE + 1, 1, 0, 0xF0, 10, 0, b"\x03\x00\x05" + b"\x99\x98") if PROTOCOL_MINOR < 15 else None
    same = Frame(VERSION_BYTE, 1, 0, 0xF0, 10, 0, b"\x03\x00\x05\x99\x98")
    assert decode_message(body)["request_id"] == 5
    if newer is not None:
        m = decode_message(encode_frame(newer))
        assert m.fields == {"request_seq": 3, "request_id": 5} and m.version == VERSION_BYTE + 1
    with pytest.raises(FieldError):
        decode_message(encode_frame(same))


def test_message_same_as_is_strict():
    a = decode_message(encode_message("status", GOOD_STATUS, seq=1, src=1, dst=0))
    b = copy.deepcopy(a)
    assert a.same_as(b)
    b.fields["head_step"] = -6
    assert not a.same_as(b)
    c = copy.deepcopy(a)
    c.fields["laser_on"] = 0        # 0 is not False for a bool field
    assert not a.same_as(c)
    assert not a.same_as("status")
