"""Generate ``test_vectors.json``: wire bytes and their meaning for every message type.

Run once when the protocol changes (``python firmware_protocol/make_vectors.py``) and commit the
frozen JSON; ``tests/test_protocol_vectors.py`` decodes every vector to its stated meaning and
encodes the meaning back to the same bytes, so the codec can never drift silently from the
vectors a firmware implementation is tested against. ``--check`` compares instead of writing
(exit code 1 on a difference).

Vector format (one JSON object each)::

    {"name": ..., "description": ..., "valid": true, "hex": "00 ... 00",
     "message": {"name", "msg_id", "seq", "src", "dst", "flags", "fields"}}
    {"name": ..., "description": ..., "valid": false, "hex": ..., "error_kind": "crc"}

In ``fields``, ``bytes`` values are lowercase hex strings and a ``profile`` is an object with
``index, step, direction, timestamp_us, exposure_us, u_px, peak_dn, quality`` (already on the
wire's quantisation grid, so exact).
"""

from __future__ import annotations

import argparse
import json
import sys
import zlib
from pathlib import Path

import numpy as np

from ulscal.protocol.framing import Frame, cobs_encode, encode_frame
from ulscal.protocol.messages import decode_message, encode_message
from ulscal.protocol.profile import EDGE, LOW_SNR, MULTI_PEAK, SATURATED, VALID, WIDE, ProfileRecord
from ulscal.protocol.table import TABLE, VERSION_BYTE, ErrorCode, ErrorFlag, FrameFlag, DeviceState, ScanEnd

OUT = Path(__file__).resolve().parent / "test_vectors.json"


def profile_small() -> ProfileRecord:
    """16 rows: a stripe with a 3-row gap, a saturated and a multi-peak row, an edge row."""
    u = np.array([402.25, 402.5, 402.359375, 0, 0, 0, 401.015625, 400.75, 400.8125, 401.0, 400.5, 399.984375,
                  399.5, 399.25, 399.0, 751.4375])
    pk = np.array([40, 55, 61, 0, 0, 0, 250, 251, 180, 120, 96, 90, 85, 70, 42, 12], dtype=float)
    q = np.array([1, 1, 1, 0, 0, 0, 1 | SATURATED, 1 | SATURATED, 1, 1 | MULTI_PEAK, 1, 1, 1, 1, 1 | LOW_SNR,
                  1 | EDGE | LOW_SNR], dtype=np.uint8)
    return ProfileRecord(41, -2300, 1, 1_234_567_890, 3999.5, u, pk, q)


def profile_invalid() -> ProfileRecord:
    """8 rows, none valid (nothing hit): only quality runs are sent."""
    q = np.array([0, 0, 0, WIDE, WIDE, 0, 0, 0], dtype=np.uint8)
    return ProfileRecord(42, -2299, -1, 1_234_600_000, 4000.0, np.zeros(8), np.zeros(8), q)


def profile_edges() -> ProfileRecord:
    """Edge values: negative u, jumps across the image, zero and large peaks, u on the 1/64 grid."""
    u = np.array([-0.5, 751.484375, 0.0, 376.015625, 376.015625, 1023.984375])
    pk = np.array([0.0, 4095.0, 1.0, 65535.0, 65534.0, 7.0])
    q = np.full(6, VALID, dtype=np.uint8)
    return ProfileRecord(4_294_967_295, 2_147_483_647, -1, 2**64 - 1, 0.0, u, pk, q)


def profile_dict(r: ProfileRecord) -> dict:
    return {"index": r.index, "step": r.step, "direction": r.direction, "timestamp_us": r.timestamp_us,
            "exposure_us": r.exposure_us, "u_px": r.u_px.tolist(), "peak_dn": r.peak_dn.tolist(),
            "quality": r.quality.astype(int).tolist()}


def json_fields(msg) -> dict:
    out = {}
    for k, v in msg.fields.items():
        if isinstance(v, ProfileRecord):
            out[k] = profile_dict(v)
        elif isinstance(v, bytes):
            out[k] = v.hex()
        else:
            out[k] = v
    return out


PARAMS = {"address": 1, "baud": 115200, "sector_start_step": -4722, "sector_end_step": 4722, "step_size_steps": 5,
          "exposure_us": 4000, "gain_db": 6.0, "laser_power_pct": 80, "threshold_dn": 8}

# (vector name, message, fields, seq, src, dst, flags, description)
CASES = [
    ("identify", "identify", {}, 0, 0, 1, FrameFlag.SYNC, "first command after opening the port (SYNC)"),
    ("identify_reply", "identify_reply",
     {"request_seq": 0, "protocol_major": 1, "protocol_minor": 1, "serial_number": "ULS100-SIM-0001",
      "firmware_version": "1.1.0", "device_profile": "uls100", "image_width_px": 752, "image_height_px": 582,
      "step_deg": 0.018000000715255737, "max_held_profiles": 256, "max_chunk_bytes": 1024,
      "sector_min_step": -4722, "sector_max_step": 4722},
     0, 1, 0, FrameFlag.SYNC, "first frame of the device after power-up (SYNC)"),
    ("get_params", "get_params", {}, 1, 0, 1, 0, ""),
    ("params", "params", {"request_seq": 1, **PARAMS}, 1, 1, 0, 0, ""),
    ("set_params", "set_params", {**PARAMS, "exposure_us": 2500, "gain_db": 12.5}, 2, 0, 1, 0, ""),
    ("laser_broadcast", "laser", {"on": False}, 3, 0, 255, 0, "all lasers off, broadcast (never answered)"),
    ("laser_on", "laser", {"on": True}, 4, 0, 1, 0, ""),
    ("move_to_step_zero", "move_to_step", {"step": 0}, 256, 0, 1, 0,
     "escaped zeros: the body and the high seq byte are all 0x00 bytes, every one stuffed by COBS"),
    ("move_to_step", "move_to_step", {"step": -1200}, 5, 0, 1, 0, ""),
    ("home", "home", {}, 6, 0, 1, 0, ""),
    ("start_scan", "start_scan", {"first_profile_index": 0}, 7, 0, 1, 0, ""),
    ("stop_scan", "stop_scan", {}, 8, 0, 255, 0, "broadcast stop"),
    ("get_status", "get_status", {}, 9, 0, 1, 0, ""),
    ("status", "status",
     {"request_seq": 9, "state": int(DeviceState.SCANNING), "head_step": -1195, "temperature_c": 31.25,
      "error_flags": int(ErrorFlag.RX_ERRORS), "laser_on": True, "next_profile_index": 120,
      "held_first_index": 0, "held_count": 120}, 9, 1, 0, 0, ""),
    ("capture_image", "capture_image", {"laser_on": False, "exposure_us": 0}, 10, 0, 1, 0, ""),
    ("image_info", "image_info",
     {"request_seq": 10, "image_id": 3, "width_px": 752, "height_px": 582, "bytes_per_pixel": 1, "chunk_bytes": 1024,
      "n_chunks": 428, "image_crc32": 0x1D2C3B4A, "step": 0, "direction": 1, "timestamp_us": 987654321,
      "exposure_us": 4000.0, "laser_on": False}, 10, 1, 0, 0, ""),
    ("get_image_chunk", "get_image_chunk", {"image_id": 3, "chunk": 427}, 11, 0, 1, 0, ""),
    ("image_chunk", "image_chunk",
     {"request_seq": 11, "image_id": 3, "chunk": 427, "n_chunks": 428, "data": bytes(range(1, 256)) + bytes(45)},
     11, 1, 0, 0, "a 255-byte non-zero run (a full 254-byte COBS block) followed by 45 zero bytes"),
    ("cal_write", "cal_write",
     {"chunk": 0, "n_chunks": 1, "total_bytes": 24, "data": b'{"schema":"ulscal.cal/1"}'[:24]}, 12, 0, 1, 0, ""),
    ("cal_commit", "cal_commit", {"total_bytes": 24, "crc32": zlib.crc32(b'{"schema":"ulscal.cal/1"}'[:24])},
     13, 0, 1, 0, ""),
    ("cal_read_info", "cal_read_info", {}, 14, 0, 1, 0, ""),
    ("cal_info", "cal_info",
     {"request_seq": 14, "total_bytes": 24, "crc32": zlib.crc32(b'{"schema":"ulscal.cal/1"}'[:24]),
      "chunk_bytes": 1024, "n_chunks": 1}, 14, 1, 0, 0, ""),
    ("cal_read", "cal_read", {"chunk": 0}, 15, 0, 1, 0, ""),
    ("cal_chunk", "cal_chunk", {"request_seq": 15, "chunk": 0, "n_chunks": 1, "data": b'{"schema":"ulscal.cal/1"}'[:24]},
     15, 1, 0, 0, ""),
    ("retransmit_profile", "retransmit_profile", {"profile_index": 41}, 16, 0, 1, 0, ""),
    ("profile", "profile", {"profile": profile_small()}, 1000, 1, 0, 0,
     "16-row profile: a 3-row gap, saturated / multi-peak / low-SNR / edge rows"),
    ("profile_replay", "profile", {"profile": profile_small()}, 1043, 1, 0, FrameFlag.REPLAY,
     "the same profile resent on retransmit_profile (REPLAY)"),
    ("profile_all_invalid", "profile", {"profile": profile_invalid()}, 1001, 1, 0, 0, "no valid row"),
    ("profile_edges", "profile", {"profile": profile_edges()}, 65535, 1, 0, 0,
     "extreme header values, negative u, jumps across the image, seq 65535 (wraps to 0 next)"),
    ("scan_done", "scan_done",
     {"first_profile_index": 0, "n_profiles": 1889, "reason": int(ScanEnd.COMPLETE), "error_flags": 0},
     1002, 1, 0, 0, ""),
    ("ack", "ack", {"request_seq": 5, "request_id": 0x05}, 17, 1, 0, 0, "move_to_step accepted"),
    ("ack_retry", "ack", {"request_seq": 5, "request_id": 0x05}, 17, 1, 0, FrameFlag.RETRY,
     "the cached reply re-sent to a retried command (same seq, RETRY)"),
    ("nak", "nak", {"request_seq": 16, "request_id": 0x10, "error_code": int(ErrorCode.PROFILE_NOT_HELD),
                    "detail": "profile 41 not held (held 900..1155)"}, 18, 1, 0, 0, ""),
    ("error", "error", {"error_code": int(ErrorCode.HARDWARE_FAULT), "error_flags": int(ErrorFlag.MOTOR_STALL),
                        "detail": "stall at step 311 (µstep driver fault)"}, 19, 1, 0, 0,
     "unsolicited, during a scan; UTF-8 in the detail"),
]


def make_vectors() -> dict:
    vectors = []
    for name, msg, fields, seq, src, dst, flags, desc in CASES:
        wire = encode_message(msg, fields, seq=seq, src=src, dst=dst, flags=int(flags))
        m = decode_message(wire)
        vectors.append({"name": name, "description": desc, "valid": True, "hex": wire.hex(),
                        "message": {"name": m.name, "msg_id": m.msg_id, "seq": m.seq, "src": m.src, "dst": m.dst,
                                    "flags": m.flags, "fields": json_fields(m)}})
    # invalid frames, each with the event kind the streaming decoder must report
    good = bytearray(encode_message("get_status", {}, seq=9, src=0, dst=1))
    raw = bytearray(Frame(VERSION_BYTE, 0, 1, 0x09, 9, 0, b"").pack())
    bad_crc = bytearray(raw)
    bad_crc[-1] ^= 0x01
    unknown = Frame(VERSION_BYTE, 0, 1, 0x7E, 20, 0, b"")
    other_major = Frame(((TABLE.major + 1) << 4) | 0, 0, 1, 0x01, 21, 0, b"")
    short_body = Frame(VERSION_BYTE, 0, 1, 0x05, 22, 0, b"\x01\x02")  # move_to_step needs 4 bytes
    bad_addr = Frame(VERSION_BYTE, 1, 0, 0x05, 23, 0, (100).to_bytes(4, "little"))  # a command sent by a device
    bad_cobs = bytearray(good)
    bad_cobs[1] = 0xFE  # first code byte points past the end
    invalid = [
        ("crc_broken", b"\x00" + cobs_encode(bytes(bad_crc)) + b"\x00", "crc",
         "get_status with the last CRC bit flipped"),
        ("bad_cobs", bytes(bad_cobs), "cobs", "get_status whose first COBS code byte was hit by noise"),
        ("too_short", b"\x00" + cobs_encode(bytes([VERSION_BYTE]) + b"\x00\x01\x09") + b"\x00", "too_short",
         "4 bytes: no room for a CRC"),
        ("bad_version", encode_frame(other_major), "bad_version",
         f"identify from a protocol {TABLE.major + 1}.0 host (valid CRC)"),
        ("unknown_message", encode_frame(unknown), "unknown_message", "valid frame, message id 0x7E not in the table"),
        ("bad_body", encode_frame(short_body), "bad_body", "move_to_step with a 2-byte body (needs 4)"),
        ("bad_address", encode_frame(bad_addr), "bad_address", "move_to_step sent from address 1 to the host"),
    ]
    for name, wire, kind, desc in invalid:
        vectors.append({"name": name, "description": desc, "valid": False, "hex": bytes(wire).hex(),
                        "error_kind": kind})
    return {"schema": "ulscal.protocol.vectors/1", "protocol": {"major": TABLE.major, "minor": TABLE.minor},
            "generated_by": "firmware_protocol/make_vectors.py", "vectors": vectors}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", action="store_true", help="compare with the frozen file instead of writing it")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    text = json.dumps(make_vectors(), indent=1, ensure_ascii=False) + "\n"
    if args.check:
        same = args.out.exists() and args.out.read_text(encoding="utf-8") == text
        print(f"{args.out}: {'identical' if same else 'DIFFERS from the codec output'}")
        return 0 if same else 1
    args.out.write_text(text, encoding="utf-8")
    print(f"wrote {args.out} ({len(make_vectors()['vectors'])} vectors)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
