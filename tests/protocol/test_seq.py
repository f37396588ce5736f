from __future__ import annotations

from cablectl.protocol import SeqTracker


def test_consecutive_seqs_lose_nothing_and_wrap() -> None:
    tracker = SeqTracker()
    for seq in [*range(250, 256), *range(0, 5)]:
        assert tracker.observe(seq) == 0
    assert (tracker.received, tracker.lost, tracker.repeats) == (11, 0, 0)
    assert tracker.loss_ratio == 0.0


def test_gaps_count_losses_across_the_wrap() -> None:
    tracker = SeqTracker()
    tracker.observe(10)
    assert tracker.observe(13) == 2  # 11 and 12 lost
    assert tracker.observe(254) == 240
    assert tracker.observe(1) == 2  # 255 and 0 lost
    assert tracker.received == 4
    assert tracker.lost == 244
    assert tracker.loss_ratio == 244 / 248


def test_repeat_and_reset() -> None:
    tracker = SeqTracker()
    tracker.observe(5)
    assert tracker.observe(5) == 0
    assert tracker.repeats == 1
    tracker.reset()
    assert tracker.observe(0) == 0  # the board restarted at 0: not 250 losses
    assert tracker.lost == 0
    assert tracker.received == 3
