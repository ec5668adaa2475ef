"""Frozen test vectors (firmware_protocol/test_vectors.json): decode to the stated meaning, encode back
to the same bytes; and the byte-level example of PROTOCOL.md built by hand, independently of the codec."""

import json
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest

from ulscal.protocol import (AddressError, BadFrame, FieldError, FramingError, MessageDecoder, UnknownMessageError,
                             decode_message, encode_message)
from ulscal.protocol.profile import ProfileRecord
from ulscal.protocol.table import TABLE

ROOT = Path(__file__).resolve().parents[1]
DOC = json.loads((ROOT / "firmware_protocol" / "test_vectors.json").read_text(encoding="utf-8"))
VECTORS = DOC["vectors"]
VALID = [v for v in VECTORS if v["valid"]]
INVALID = [v for v in VECTORS if not v["valid"]]
ONE_SHOT_ERROR = {"crc": FramingError, "cobs": FramingError, "too_short": FramingError, "too_long": FramingError,
                  "bad_version": FramingError, "unknown_message": UnknownMessageError, "bad_body": FieldError,
                  "bad_address": AddressError}


def meaning_fields(name: str, fields: dict, minor: int = TABLE.minor) -> dict:
    """The decoded meaning of a vector's ``fields``: every field of protocol ``minor``."""
    spec = TABLE.spec(name)
    out = {}
    for f in spec.fields:
        if f.since_minor > minor:
            continue
        v = fields[f.name]
        if f.type == "bytes":
            v = bytes.fromhex(v)
        elif f.type == "profile":
            v = ProfileRecord(index=v["index"], step=v["step"], direction=v["direction"],
                              timestamp_us=v["timestamp_us"], exposure_us=v["exposure_us"], u_px=np.array(v["u_px"]),
                              peak_dn=np.array(v["peak_dn"]), quality=np.array(v["quality"], dtype=np.uint8))
        out[f.name] = v
    return out


def test_vector_file_covers_every_message_and_the_required_cases():
    assert DOC["protocol"] == {"major": TABLE.major, "minor": TABLE.minor}
    covered = {v["message"]["name"] for v in VALID}
    assert covered == set(TABLE.by_name), set(TABLE.by_name) - covered
    assert sum(v["message"]["name"] == "profile" for v in VALID) >= 3
    assert {v["error_kind"] for v in INVALID} >= {"crc", "cobs", "too_short", "bad_version", "unknown_message",
                                                   "bad_body", "bad_address"}
    # an escaped-zero case: a frame whose pre-COBS bytes hold a run of zeros
    assert any(v["name"] == "move_to_step_zero" for v in VALID)


@pytest.mark.parametrize("v", VALID, ids=lambda v: v["name"])
def test_valid_vector_decodes_to_its_meaning_and_encodes_back(v):
    wire = bytes.fromhex(v["hex"])
    want = v["message"]
    m = decode_message(wire)
    assert (m.name, m.msg_id, m.seq, m.src, m.dst, m.flags) == (want["name"], want["msg_id"], want["seq"], want["src"],
                                                                want["dst"], want["flags"])
    fields = meaning_fields(want["name"], want["fields"])
    for k, val in fields.items():
        got = m.fields[k]
        if isinstance(val, ProfileRecord):
            assert got.same_as(val), k
        else:
            assert type(got) is type(val) and got == val, (k, got, val)
    assert encode_message(want["name"], fields, seq=want["seq"], src=want["src"], dst=want["dst"],
                          flags=want["flags"]) == wire
    assert MessageDecoder().feed(wire)[0].same_as(m)


@pytest.mark.parametrize("v", INVALID, ids=lambda v: v["name"])
def test_invalid_vector_is_rejected_with_its_kind(v):
    wire = bytes.fromhex(v["hex"])
    with pytest.raises(ONE_SHOT_ERROR[v["error_kind"]]) as e:
        decode_message(wire)
    if isinstance(e.value, FramingError):
        assert e.value.kind == v["error_kind"]
    out = MessageDecoder().feed(wire)
    assert len(out) == 1 and isinstance(out[0], BadFrame) and out[0].kind.value == v["error_kind"]


def test_generator_reproduces_the_frozen_file():
    r = subprocess.run([sys.executable, str(ROOT / "firmware_protocol" / "make_vectors.py"), "--check"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


def test_byte_level_example_of_protocol_md_by_hand():
    # move_to_step(step=-1200) from the host (0) to device 1, seq 5, no flags — built byte by byte
    header = bytes([0x11, 0x00, 0x01, 0x05, 0x05, 0x00, 0x00])     # version 1.1, src, dst, id, seq LE, flags
    body = (-1200).to_bytes(4, "little", signed=True)              # 50 fb ff ff
    raw = header + body
    raw += zlib.crc32(raw).to_bytes(4, "little")
    assert raw.hex(" ") == "11 00 01 05 05 00 00 50 fb ff ff 0b 1e e6 c5"
    # COBS by hand: blocks "10" | "01 05 05" | "" | "50 fb ff ff cb c1 68 04"
    cobs = bytes([0x02, 0x11, 0x04, 0x01, 0x05, 0x05, 0x01, 0x09]) + raw[7:]
    wire = b"\x00" + cobs + b"\x00"
    assert encode_message("move_to_step", {"step": -1200}, seq=5, src=0, dst=1) == wire
    # the device's ack: request_seq 5, request_id 0x05, from 1 to 0, its seq 17
    ack_raw = bytes([0x11, 0x01, 0x00, 0xF0, 0x11, 0x00, 0x00, 0x05, 0x00, 0x05])
    ack_raw += zlib.crc32(ack_raw).to_bytes(4, "little")
    ack = encode_message("ack", {"request_seq": 5, "request_id": 5}, seq=17, src=1, dst=0)
    assert ack.hex(" ") == "00 03 11 01 03 f0 11 01 02 05 06 05 " + ack_raw[-4:].hex(" ") + " 00"
    md = (ROOT / "firmware_protocol" / "PROTOCOL.md").read_text(encoding="utf-8")
    assert wire.hex(" ") in md and ack.hex(" ") in md


def test_protocol_md_lists_every_message_with_its_id():
    md = (ROOT / "firmware_protocol" / "PROTOCOL.md").read_text(encoding="utf-8")
    for spec in TABLE.messages:
        fields = ", ".join(f"`{f.name}` {f.type}" for f in spec.fields) or "—"
        row_start = f"| 0x{spec.msg_id:02X} | `{spec.name}` | "
        assert row_start in md, spec.name
        line = md[md.index(row_start):].split("\n", 1)[0]
        assert line.replace(" (state)", "").replace(" (scan_end)", "").replace(" (error_code)", "").startswith(
            row_start + fields), (spec.name, line)


# ----------------------------------------------------------------------------- the older minor (1.0), frozen
DOC_1_0 = json.loads((ROOT / "firmware_protocol" / "test_vectors_1.0.json").read_text(encoding="utf-8"))


@pytest.mark.parametrize("v", [v for v in DOC_1_0["vectors"] if v["valid"]], ids=lambda v: v["name"])
def test_every_frozen_1_0_vector_decodes_with_the_fields_1_1_appended_as_absent(v):
    assert DOC_1_0["protocol"] == {"major": 1, "minor": 0} and TABLE.minor >= 1
    m = decode_message(bytes.fromhex(v["hex"]))
    want = v["message"]
    assert (m.name, m.seq, m.src, m.dst, m.flags, m.version) == (want["name"], want["seq"], want["src"], want["dst"],
                                                                 want["flags"], 0x10)
    spec = TABLE.spec(want["name"])
    old = {f.name for f in spec.fields if f.since_minor == 0}
    assert set(want["fields"]) == old
    for k, val in meaning_fields(want["name"], want["fields"], minor=0).items():
        got = m.fields[k]
        assert got.same_as(val) if isinstance(val, ProfileRecord) else (type(got) is type(val) and got == val), k
    assert all(m.fields[f.name] is None for f in spec.fields if f.since_minor > 0)


def test_a_1_0_identify_reply_carrying_the_1_1_fields_is_a_bad_body():
    # from an older minor the body must match exactly that minor's fields (PROTOCOL.md §10)
    from ulscal.protocol.framing import Frame, encode_frame
    from ulscal.protocol.messages import _CODECS

    v = next(v for v in DOC_1_0["vectors"] if v["name"] == "identify_reply")
    m10 = decode_message(bytes.fromhex(v["hex"]))
    m11 = decode_message(encode_message("identify_reply", {**m10.fields, "sector_min_step": -5, "sector_max_step": 5},
                                        seq=m10.seq, src=m10.src, dst=m10.dst))
    assert (m11["sector_min_step"], m11["sector_max_step"]) == (-5, 5) and m11.version == 0x11
    body = _CODECS[m11.msg_id].encode(m11.fields)
    with pytest.raises(FieldError, match="bytes after the last field"):
        decode_message(encode_frame(Frame(0x10, 1, 0, m11.msg_id, 3, 0, body)))


def test_the_table_refuses_a_field_appended_out_of_order(tmp_path):
    from ulscal.protocol.errors import MessageTableError
    from ulscal.protocol.table import TABLE_PATH, MessageTable

    doc = json.loads(Path(TABLE_PATH).read_text(encoding="utf-8"))
    msg = next(m for m in doc["messages"] if m["name"] == "identify_reply")
    msg["fields"].append({"name": "later", "type": "u8"})          # since_minor 0 after since_minor 1 fields
    with pytest.raises(MessageTableError, match="only appends fields"):
        MessageTable(doc)
    msg["fields"][-1]["since_minor"] = 9
    with pytest.raises(MessageTableError, match="since_minor 9"):
        MessageTable(doc)
