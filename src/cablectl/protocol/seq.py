"""Loss detection from SEQ gaps (mod 256), for the host's link statistics."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["SeqTracker"]


@dataclass(slots=True)
class SeqTracker:
    """Counts received and lost frames of one direction from their sequence numbers.

    A step of ``d = (seq - previous) mod 256`` means ``d - 1`` frames were lost;
    ``d == 0`` (the same SEQ again) is counted as a repeat, not a loss. More than
    255 consecutive losses cannot be seen from an 8-bit SEQ and are undercounted.
    Call :meth:`reset` when the peer restarts numbering (the board after a reset).
    """

    received: int = 0
    lost: int = 0
    repeats: int = 0
    last_seq: int | None = None

    def observe(self, seq: int) -> int:
        """Record a received SEQ; return how many frames were lost just before it."""
        seq &= 0xFF
        gap = 0
        if self.last_seq is not None:
            step = (seq - self.last_seq) & 0xFF
            if step == 0:
                self.repeats += 1
            else:
                gap = step - 1
        self.lost += gap
        self.received += 1
        self.last_seq = seq
        return gap

    def reset(self) -> None:
        """Forget the previous SEQ (the peer restarted at 0); keep the totals."""
        self.last_seq = None

    @property
    def loss_ratio(self) -> float:
        """Lost / (received + lost), 0.0 before anything was seen."""
        total = self.received + self.lost
        return self.lost / total if total else 0.0
