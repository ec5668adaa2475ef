"""Fuzz: 10^5 random corruptions of a recorded stream of profile frames.

Corruptions: bit flips, byte drops, insertions, truncations (with or without the delimiter),
short garbage bursts and long bursts spanning frames. For every corrupted copy of the stream,
fed to the streaming decoder in random-size chunks:

- no exception, bounded memory (``pending_bytes`` ≤ one maximum frame) and bounded work (at
  most one event per delimiter or flood);
- NO corrupt frame accepted: every accepted frame equals an original frame exactly, in order;
- resynchronisation within one frame: every frame whose own bytes are intact is decoded — in
  particular the first intact frame after each corruption;
- every lost frame is detectable: `SequenceTracker` over the accepted frames (seq wraps at
  65536 inside the stream) reports exactly the sequence numbers of the frames not accepted.

One pass in 40 runs the message layer (`MessageDecoder`) and checks that every accepted profile
is `same_as` the profile sent.
"""

import numpy as np

from ulscal.protocol import BadFrame, FrameDecoder, Message, MessageDecoder, SequenceTracker, encode_message
from ulscal.protocol.compress import quantize_profile
from ulscal.protocol.framing import decode_frame, max_wire_bytes
from ulscal.protocol.testing import synthetic_profile

N_CORRUPTIONS = 100_000
N_FRAMES = 240
SEQ0 = 65_436          # the stream's sequence numbers wrap from 65535 to 0


def recorded_stream(rng):
    wires, profiles = [], []
    for k in range(N_FRAMES):
        n_rows = 582 if k % 4 else int(rng.integers(8, 300))
        r = synthetic_profile(rng, n_rows=n_rows, noise_px=float(rng.uniform(0.1, 0.3)),
                              n_gaps=int(rng.integers(0, 6)), index=k, step=-2000 + 5 * k,
                              timestamp_us=10**9 + 40_000 * k)
        wires.append(encode_message("profile", {"profile": r}, seq=(SEQ0 + k) % 65536, src=1, dst=0))
        profiles.append(quantize_profile(r))
    return wires, profiles


def corrupt(stream, starts, ends, rng):
    """Apply non-overlapping random corruptions; return (bytes, n_corruptions, damaged frame mask)."""
    n = len(starts)
    targets = np.flatnonzero(rng.random(n) < 0.45)
    targets = targets[(targets > 0) & (targets < n - 1)]       # first and last frames stay intact
    ops = []                                                  # (a, b, replacement)
    damaged = np.zeros(n, dtype=bool)
    limit = starts[-1]                                        # never touch the last frame
    prev_end = 0
    for k in targets:
        s, e = int(starts[k]), int(ends[k])
        kind = int(rng.integers(0, 6))
        if kind == 0:                                         # bit flip (delimiters included)
            p = int(rng.integers(s, e))
            a, b, rep = p, p + 1, bytes([stream[p] ^ (1 << int(rng.integers(0, 8)))])
        elif kind == 1:                                       # byte drop
            p = int(rng.integers(s, e))
            a, b, rep = p, p + 1, b""
        elif kind == 2:                                       # insertion inside the frame
            p = int(rng.integers(s + 1, e))
            a, b, rep = p, p, rng.integers(0, 256, int(rng.integers(1, 17))).astype(np.uint8).tobytes()
        elif kind == 3:                                       # truncation (power cut mid-frame)
            keep = int(rng.integers(0, 2))                    # keep the trailing delimiter or not
            p = int(rng.integers(s + 1, e - 1))
            a, b, rep = p, e - keep, b""
        else:                                                 # garbage burst; 1 in 25 is long
            L = int(rng.integers(1, 65)) if rng.random() > 0.04 else int(rng.integers(500, 4000))
            p = int(rng.integers(s, e))
            g = rng.integers(0, 256, L).astype(np.uint8)
            g[rng.random(L) < 0.05] = 0
            a, b, rep = p, min(p + L, limit), g[:min(p + L, limit) - p].tobytes()
        if a < prev_end or b > limit or (a == b and not rep):
            continue
        prev_end = max(b, a + 1)
        ops.append((a, b, rep))
        if a == b:
            damaged[k] = True
        else:
            damaged |= (starts < b) & (a < ends)
    pieces, cur = [], 0
    for a, b, rep in ops:
        pieces.append(stream[cur:a])
        pieces.append(rep)
        cur = b
    pieces.append(stream[cur:])
    return b"".join(pieces), len(ops), damaged


def feed_in_chunks(dec, data, rng):
    out, i, limit = [], 0, max_wire_bytes()
    n_feeds = 0
    while i < len(data):
        k = int(rng.integers(1, 8192))
        out += dec.feed(data[i:i + k])
        n_feeds += 1
        assert dec.pending_bytes <= limit
        i += k
    return out, n_feeds


def test_fuzz_100k_corruptions_no_corrupt_frame_accepted_resync_within_one_frame_losses_detected():
    rng = np.random.default_rng(20240611)
    wires, profiles = recorded_stream(rng)
    frames = [decode_frame(w) for w in wires]
    index_of = {(f.seq, f.body): k for k, f in enumerate(frames)}
    seqs = np.array([f.seq for f in frames])
    lens = np.array([len(w) for w in wires])
    ends = np.cumsum(lens)
    starts = ends - lens
    stream = b"".join(wires)
    total = passes = frames_lost = intact_checked = 0
    while total < N_CORRUPTIONS:
        data, n_ops, damaged = corrupt(stream, starts, ends, rng)
        total += n_ops
        message_pass = passes % 40 == 0
        dec = MessageDecoder(address=0) if message_pass else FrameDecoder(address=0)
        out, n_feeds = feed_in_chunks(dec, data, rng)
        events = [x for x in out if isinstance(x, BadFrame)]
        accepted = [x for x in out if not isinstance(x, BadFrame)]
        assert len(events) <= data.count(0) + n_feeds               # bounded work
        got = []
        for x in accepted:
            if isinstance(x, Message):
                k = x.profile.index
                assert x.seq == seqs[k] and x.profile.same_as(profiles[k]), "corrupt profile accepted"
            else:
                k = index_of.get((x.seq, x.body))
                assert k is not None and x == frames[k], "corrupt frame accepted"
            got.append(k)
        assert got == sorted(set(got)), "frames out of order or duplicated"
        ok = np.zeros(N_FRAMES, dtype=bool)
        ok[got] = True
        assert not np.any(~damaged & ~ok), f"intact frames {np.flatnonzero(~damaged & ~ok)} not decoded (no resync)"
        intact_checked += int((~damaged).sum())
        # every lost frame is visible in the sequence numbers
        t = SequenceTracker()
        missing = []
        for k in got:
            ev = t.update(int(seqs[k]))
            assert ev.kind in ("first", "ok", "gap")
            missing += ev.missing()
        assert missing == seqs[~ok].tolist()
        frames_lost += int((~ok).sum())
        passes += 1
    print(f"\nfuzz: {total} corruptions in {passes} passes of {N_FRAMES} frames ({len(stream)} bytes), "
          f"{frames_lost} frames lost ({frames_lost / total:.3f} per corruption), {intact_checked} intact frames "
          f"all decoded, 0 corrupt frames accepted")
    assert total >= N_CORRUPTIONS and passes > 100
    # a corruption costs about one frame (long bursts cost more); anything near 2 means resync is broken
    assert frames_lost / total < 1.2, frames_lost / total
    assert intact_checked > total


def test_fuzz_pure_noise_between_frames_costs_nothing():
    rng = np.random.default_rng(5)
    wires, _ = recorded_stream(np.random.default_rng(6))
    wires = wires[:40]
    noisy = b"".join(rng.integers(0, 256, int(rng.integers(0, 300))).astype(np.uint8).tobytes() + w for w in wires)
    dec = FrameDecoder()
    got = [x for x in dec.feed(noisy) if not isinstance(x, BadFrame)]
    assert [decode_frame(w) for w in wires] == got
