"""SequenceTracker: gaps, duplicates, wrap at 65536, restarts with and without SYNC."""

import numpy as np
import pytest

from ulscal.protocol.errors import FieldError
from ulscal.protocol.sequence import SequenceTracker


def kinds(t, seqs, sync=()):
    return [t.update(s, sync=(i in sync)).kind for i, s in enumerate(seqs)]


def test_in_order_across_the_wrap():
    t = SequenceTracker()
    assert kinds(t, [65533, 65534, 65535, 0, 1]) == ["first", "ok", "ok", "ok", "ok"]
    assert (t.lost, t.duplicates, t.expected) == (0, 0, 2)


def test_gap_across_the_wrap_lists_the_lost_numbers():
    t = SequenceTracker()
    t.update(65534)
    ev = t.update(2)
    assert ev.kind == "gap" and ev.lost == 3 and ev.missing() == [65535, 0, 1]
    assert t.lost == 3 and t.update(3).kind == "ok"


def test_duplicates_are_flagged_and_do_not_move_the_window():
    t = SequenceTracker()
    assert kinds(t, [10, 11, 11, 10, 12]) == ["first", "ok", "duplicate", "duplicate", "ok"]
    assert t.duplicates == 2 and not t.update(12).accept


def test_restart_with_sync_flag():
    t = SequenceTracker()
    kinds(t, [500, 501])
    assert t.update(0, sync=True).kind == "reset" and t.update(1).kind == "ok"
    assert t.resets == 1 and t.lost == 0


def test_restart_without_sync_is_recognised_after_resync_after_frames():
    t = SequenceTracker(resync_after=3)
    kinds(t, [10000, 10001])      # counter restarts "behind" the last number: duplicates, then a reset
    assert kinds(t, [0, 1, 2, 3]) == ["duplicate", "duplicate", "reset", "ok"]
    t1 = SequenceTracker()        # ... or "ahead" of it: one (false) gap — hence the SYNC flag on restart
    kinds(t1, [40000, 40001])
    assert kinds(t1, [0, 1]) == ["gap", "ok"]
    # a lone retry replay is never taken for a restart
    t2 = SequenceTracker(resync_after=3)
    assert kinds(t2, [7, 8, 8, 8, 8, 9]) == ["first", "ok", "duplicate", "duplicate", "duplicate", "ok"]


def test_every_loss_pattern_is_accounted_for():
    rng = np.random.default_rng(0)
    seqs = (np.arange(200_000) + 60_000) % 65536
    keep = rng.random(seqs.size) > 0.2
    keep[0] = True
    # bursts of loss, up to 1000 frames
    for a in rng.integers(0, seqs.size - 1000, 30):
        keep[a:a + int(rng.integers(1, 1000))] = False
    keep[-1] = True
    t = SequenceTracker()
    missing = []
    for s in seqs[keep]:
        ev = t.update(int(s))
        assert ev.kind in ("first", "ok", "gap")
        missing += ev.missing()
    assert missing == seqs[~keep].tolist()
    assert t.lost == int((~keep).sum())


def test_bad_arguments():
    with pytest.raises(FieldError):
        SequenceTracker().update(65536)
    with pytest.raises(FieldError):
        SequenceTracker().update(True)
    with pytest.raises(FieldError):
        SequenceTracker(modulus=7)
    with pytest.raises(FieldError):
        SequenceTracker(resync_after=0)
    t = SequenceTracker(modulus=2**32)
    t.update(2**32 - 1)
    assert t.update(1).missing() == [0]
