"""Loss and duplicate detection from the u16 sequence numbers of one sender.

Every sender numbers its frames ``seq = 0, 1, 2, …`` modulo 65536 (+1 per *new* frame; a retry
repeats the number with ``FrameFlag.RETRY``). A serial link never reorders frames, so for the
frames that arrive from one sender, with ``d = (seq − expected) mod 65536``:

- ``d == 0``: in order;
- ``0 < d < 32768``: ``d`` frames were lost (seqs ``expected … seq − 1``) — a gap;
- ``d ≥ 32768``: the number is *behind*: a duplicate (a retry, or the device's cached reply to
  one), to be ignored — unless the sender restarted: a frame flagged ``SYNC`` (first frame after
  power-up / port opening) re-bases the tracker at once, and ``resync_after`` consecutive
  behind-frames with consecutive numbers re-base it too (a restart whose SYNC frame was lost).
  A restart without SYNC whose new numbers land *ahead* of the old ones looks like one large
  gap; the client also sees the restart in ``status`` (state BOOT, error flag BROWNOUT).

A gap of 32768 frames or more cannot be told from a duplicate; at 100 frames/s that is 5.5
minutes without a single good frame — a dead link, which the client detects by its timeouts.

Public API
----------
``SequenceTracker(modulus=65536, resync_after=3)``
    ``update(seq, *, sync=False) -> SeqEvent``; ``expected``; counters ``received``, ``lost``,
    ``duplicates``, ``resets``; ``reset()``.
``SeqEvent``
    ``kind`` (``"first"``, ``"ok"``, ``"gap"``, ``"duplicate"``, ``"reset"``), ``seq``, ``lost``,
    ``first_missing``; ``missing()`` lists the lost numbers.

Keep one tracker per sender (the host: one per device address), fed with frames that passed
framing. Example::

    >>> t = SequenceTracker()
    >>> [t.update(s).kind for s in (65534, 65535, 1, 1)]
    ['first', 'ok', 'gap', 'duplicate']
    >>> t.lost
    1
"""

from __future__ import annotations

from dataclasses import dataclass

from ulscal.protocol.errors import FieldError

__all__ = ["SequenceTracker", "SeqEvent"]


@dataclass(frozen=True)
class SeqEvent:
    """What one received sequence number means (see the module docstring).

    Attributes
    ----------
    kind : str
        ``"first"`` (tracker was empty), ``"ok"``, ``"gap"``, ``"duplicate"``, ``"reset"``.
    seq : int
    lost : int
        Frames lost just before this one (``"gap"`` only, else 0).
    first_missing : int or None
        First lost number (``"gap"`` only).
    modulus : int
    """

    kind: str
    seq: int
    lost: int = 0
    first_missing: int | None = None
    modulus: int = 65536

    def missing(self) -> list:
        """The lost sequence numbers, in order (empty unless ``kind == "gap"``)."""
        if self.first_missing is None:
            return []
        return [(self.first_missing + k) % self.modulus for k in range(self.lost)]

    @property
    def accept(self) -> bool:
        """False for a duplicate (drop it), True otherwise."""
        return self.kind != "duplicate"


class SequenceTracker:
    """Sequence numbers of one sender → gaps, duplicates and restarts (module docstring).

    Parameters
    ----------
    modulus : int
        Size of the sequence space (65536 for the frame header's u16).
    resync_after : int
        Consecutive behind-frames with consecutive numbers that mean the sender restarted.
    """

    def __init__(self, modulus: int = 65536, resync_after: int = 3):
        if not (isinstance(modulus, int) and modulus >= 4 and modulus % 2 == 0):
            raise FieldError(f"modulus must be an even int ≥ 4; got {modulus!r}")
        if not (isinstance(resync_after, int) and resync_after >= 1):
            raise FieldError(f"resync_after must be an int ≥ 1; got {resync_after!r}")
        self.modulus = modulus
        self.resync_after = resync_after
        self.received = 0
        self.lost = 0
        self.duplicates = 0
        self.resets = 0
        self.reset()

    def reset(self) -> None:
        """Forget the expected number (the next frame is ``"first"``); counters are kept."""
        self.expected: int | None = None
        self._behind_last: int | None = None
        self._behind_run = 0

    def update(self, seq: int, *, sync: bool = False) -> SeqEvent:
        """Account for one received frame.

        Parameters
        ----------
        seq : int
            Its sequence number, 0 ≤ seq < modulus.
        sync : bool
            Its ``FrameFlag.SYNC`` bit (the sender restarted its counter).

        Returns
        -------
        SeqEvent
        """
        M = self.modulus
        if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq < M:
            raise FieldError(f"seq must be an int in 0..{M - 1}; got {seq!r}")
        self.received += 1
        if self.expected is None or sync:
            kind = "first" if self.expected is None else "reset"
            if kind == "reset":
                self.resets += 1
            self._advance(seq)
            return SeqEvent(kind, seq, modulus=M)
        d = (seq - self.expected) % M
        if d == 0:
            self._advance(seq)
            return SeqEvent("ok", seq, modulus=M)
        if d < M // 2:
            first = self.expected
            self.lost += d
            self._advance(seq)
            return SeqEvent("gap", seq, lost=d, first_missing=first, modulus=M)
        # behind: a duplicate, or a restarted sender whose SYNC frame was lost
        if self._behind_last is not None and seq == (self._behind_last + 1) % M:
            self._behind_run += 1
        else:
            self._behind_run = 1
        self._behind_last = seq
        if self._behind_run >= self.resync_after:
            self.resets += 1
            self._advance(seq)
            return SeqEvent("reset", seq, modulus=M)
        self.duplicates += 1
        return SeqEvent("duplicate", seq, modulus=M)

    def _advance(self, seq: int) -> None:
        self.expected = (seq + 1) % self.modulus
        self._behind_last = None
        self._behind_run = 0
