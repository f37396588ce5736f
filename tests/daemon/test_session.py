"""HostSession against a hand-driven board (the real codec on both sides)."""

from __future__ import annotations

import pytest

from cablectl.daemon.session import (
    BoardFault,
    BoardIdentified,
    BoardRefused,
    CommandAcked,
    CommandRejected,
    LinkReady,
    LinkState,
    PongReceived,
    TelemetrySample,
)
from cablectl.daemon.session import HostSession as Session
from cablectl.errors import ChannelCountMismatchError, LocalProtocolError, VersionMismatchError
from cablectl.protocol import (
    Ack,
    BoardConfig,
    Direction,
    Fault,
    FaultCode,
    FrameDecoder,
    FrameEncoder,
    Identify,
    Message,
    MsgType,
    Nack,
    NackCode,
    Pong,
    ResetCause,
    Telemetry,
)


def identify(version: int = 1) -> Identify:
    return Identify(version, 0xC0FFEE, 6, 16368, 200, 4, 100, 1)


def telemetry(t_us: int) -> Telemetry:
    return Telemetry(t_us, (8184,) * 6, (0,) * 6, 4, 0, 0, 0)


class Board:
    """Decodes what the host sent and encodes replies with the project codec."""

    def __init__(self) -> None:
        self.rx = FrameDecoder(Direction.HOST_TO_BOARD)
        self.tx = FrameEncoder()

    def got(self, data: bytes) -> list[tuple[int, Message]]:
        return [(f.seq, f.message) for f in self.rx.feed(data)]

    def send(self, *messages: Message) -> bytes:
        return b"".join(self.tx.encode(m) for m in messages)


def handshake(session: Session, board: Board) -> None:
    hello = board.got(session.poll(0.0))
    assert [m.TYPE for _, m in hello] == [MsgType.HELLO]
    events, reply = session.receive(board.send(identify()), 0.01)
    assert isinstance(events[0], BoardIdentified)
    [(_, hello_again), (seq, config)] = board.got(reply)
    assert hello_again.TYPE is MsgType.HELLO
    assert config == BoardConfig()
    events, _ = session.receive(board.send(Ack(seq, MsgType.CONFIG)), 0.02)
    assert any(isinstance(e, LinkReady) for e in events)
    assert session.state is LinkState.READY


def test_handshake_then_motor() -> None:
    session, board = Session(), Board()
    with pytest.raises(LocalProtocolError):
        session.motor([0] * 6)
    handshake(session, board)
    [(_, motor)] = board.got(session.motor([1, -2, 3, -4, 5, -6]))
    assert motor.duty == (1, -2, 3, -4, 5, -6)  # type: ignore[union-attr]


def test_hello_repeats_until_identified() -> None:
    session, board = Session(), Board()
    assert len(board.got(session.poll(0.0))) == 1
    assert session.poll(0.1) == b""
    assert len(board.got(session.poll(0.26))) == 1


def test_version_mismatch_is_refused() -> None:
    session, board = Session(), Board()
    session.poll(0.0)
    events, _ = session.receive(board.send(identify(version=2)), 0.01)
    [refused] = events
    assert isinstance(refused, BoardRefused)
    assert isinstance(refused.error, VersionMismatchError)
    assert "v2" in str(refused.error)
    assert session.state is LinkState.REFUSED
    with pytest.raises(LocalProtocolError):
        session.motor([0] * 6)


def test_events_before_a_refusal_in_the_same_chunk_are_returned() -> None:
    session, board = Session(), Board()
    session.poll(0.0)
    session.receive(board.send(identify()), 0.01)
    chunk = board.send(Fault(1, 255, 100, 5)) + board.send(identify(version=2))
    events, _ = session.receive(chunk, 0.02)
    assert [type(e) for e in events] == [BoardFault, BoardRefused]
    assert session.receive(board.send(Fault(1, 255, 100, 6)), 0.03) == ([], b"")


def test_config_nack_refuses_the_board() -> None:
    session, board = Session(), Board()
    session.poll(0.0)
    _, reply = session.receive(board.send(identify()), 0.01)
    [_, (seq, _)] = board.got(reply)
    events, _ = session.receive(board.send(Nack(seq, MsgType.CONFIG, NackCode.BAD_VALUE)), 0.02)
    assert isinstance(events[0], CommandRejected)
    assert session.state is LinkState.REFUSED
    assert session.poll(1.0) == b""  # CONFIG is no longer re-sent


def test_config_nack_not_armed_restarts_the_handshake() -> None:
    session, board = Session(), Board()
    session.poll(0.0)
    _, reply = session.receive(board.send(identify()), 0.01)
    [_, (seq, _)] = board.got(reply)
    _, again = session.receive(board.send(Nack(seq, MsgType.CONFIG, NackCode.NOT_ARMED)), 0.02)
    assert session.state is LinkState.HANDSHAKING
    assert [m.TYPE for _, m in board.got(again)] == [MsgType.HELLO]  # at once
    assert session.stats.reboots == 0  # not ready yet: no reboot


def test_estop_retransmitted_until_acked() -> None:
    session, board = Session(), Board()
    handshake(session, board)
    first = board.got(session.estop(1.0))
    assert [m.TYPE for _, m in first] == [MsgType.ESTOP]
    assert session.poll(1.01) == b""
    second = board.got(session.poll(1.021))
    assert [m.TYPE for _, m in second] == [MsgType.ESTOP]
    # An ACK of the first transmission is as good as one of the second.
    events, _ = session.receive(board.send(Ack(first[0][0], MsgType.ESTOP)), 1.03)
    assert events == [CommandAcked(MsgType.ESTOP, first[0][0])]
    assert session.poll(2.0) == b""
    assert session.stats.retransmits == 1


def test_estop_preamble_flushes_a_stalled_receiver() -> None:
    session, board = Session(), Board()
    handshake(session, board)
    # A corrupted byte that looks like LEN=64 makes the board wait for 63 more bytes.
    assert board.got(bytes([64, 1, 2])) == []
    frames = board.got(session.estop(1.0))
    assert [m.TYPE for _, m in frames] == [MsgType.ESTOP]


def test_board_clock_unwraps_and_losses_counted() -> None:
    session, board = Session(), Board()
    handshake(session, board)
    t0 = 2**32 - 5000
    events, _ = session.receive(board.send(telemetry(t0)), 1.0)
    board.tx.encode(telemetry(0))  # one frame lost on the way
    events += session.receive(board.send(telemetry((t0 + 10000) % 2**32)), 1.01)[0]
    samples = [e for e in events if isinstance(e, TelemetrySample)]
    assert [s.board_time_us for s in samples] == [t0, t0 + 10000]
    assert samples[1].frames_lost_before == 1
    assert session.stats_dict()["frames_lost"] == 1


def test_unsolicited_identify_means_reboot() -> None:
    session, board = Session(), Board()
    handshake(session, board)
    board.tx = FrameEncoder()  # the board restarted its numbering
    events, reply = session.receive(board.send(identify()), 5.0)
    assert events == [BoardIdentified(identify(), rebooted=True)]
    assert session.state is LinkState.HANDSHAKING
    assert [m.TYPE for _, m in board.got(reply)] == [MsgType.HELLO]
    assert session.stats.reboots == 1


def test_ping_round_trip() -> None:
    session, board = Session(), Board()
    [(_, ping)] = board.got(session.ping(3.0))
    events, _ = session.receive(board.send(Pong(ping.token, 1234)), 3.0005)  # type: ignore[union-attr]
    [pong] = events
    assert isinstance(pong, PongReceived)
    assert pong.rtt_s == pytest.approx(0.0005)


def test_telemetry_before_the_config_ack_is_not_a_sample() -> None:
    """R-EARLY-TELEMETRY: a board streams from HELLO on; the loop starts once CONFIG is ACKed."""
    session, board = Session(), Board()
    board.got(session.poll(0.0))
    _, reply = session.receive(board.send(identify()), 0.01)
    [_, (seq, _)] = board.got(reply)
    events, _ = session.receive(board.send(telemetry(5000)), 0.015)
    assert not [e for e in events if isinstance(e, TelemetrySample)]
    events, _ = session.receive(board.send(Ack(seq, MsgType.CONFIG), telemetry(10000)), 0.02)
    assert any(isinstance(e, LinkReady) for e in events)
    assert [e.board_time_us for e in events if isinstance(e, TelemetrySample)] == [10000]


def test_unsolicited_nack_and_early_faults_are_tolerated() -> None:
    """R-UNKNOWN-NACK, R-BEFORE-HELLO: a NACK for a frame never sent and FAULTs before the
    handshake change nothing in the handshake."""
    session, board = Session(), Board()
    board.got(session.poll(0.0))
    early = board.send(
        Identify(1, 0xC0FFEE, 6, 16368, 200, 4, 100, 8),
        Fault(FaultCode.HW_RESET, 255, 8, 0),
        Nack(99, 0x07, NackCode.UNKNOWN_TYPE),
    )
    events, reply = session.receive(early, 0.01)
    assert any(isinstance(e, BoardFault) for e in events)
    [(_, hello), (seq, _)] = board.got(reply)
    assert hello.TYPE is MsgType.HELLO
    events, _ = session.receive(board.send(Ack(seq, MsgType.CONFIG)), 0.02)
    assert any(isinstance(e, LinkReady) for e in events)
    assert session.state is LinkState.READY


def test_a_new_config_while_ready_is_sent_until_acknowledged() -> None:
    session, board = Session(), Board()
    session.poll(0.0)
    _, reply = session.receive(board.send(identify()), 0.01)
    [_, (seq, _)] = board.got(reply)
    session.receive(board.send(Ack(seq, MsgType.CONFIG)), 0.02)
    assert session.state is LinkState.READY
    new = BoardConfig(soft_min=(100,) * 6, soft_max=(16000,) * 6)
    [(seq2, sent)] = board.got(session.reconfigure(new, 0.03))
    assert sent == new
    assert len(board.got(session.poll(0.06))) == 1  # re-sent: no ACK yet
    session.receive(board.send(Ack(seq2 + 1, MsgType.CONFIG)), 0.07)
    assert session.state is LinkState.READY  # still driving
    assert session.poll(0.2) == b""  # acknowledged: nothing more to send
    assert session.board_config == new


def _ready_and_streaming(session: Session, board: Board, age_s: float) -> None:
    """Handshake at t = 0, then telemetry up to ``age_s`` (the connection's age)."""
    handshake(session, board)
    for k in range(1, 11):
        t = age_s * k / 10
        session.receive(board.send(telemetry(round(t * 1e6))), t)
        assert session.poll(t) == b""
        assert not session.handshake_expired(t)


def _answer_handshake(session: Session, board: Board, reply: bytes, t: float) -> None:
    """The rebooted board answers the HELLO in ``reply`` and ACKs the CONFIG that follows."""
    assert [m.TYPE for _, m in board.got(reply)] == [MsgType.HELLO]
    rebooted = Identify(1, 0xC0FFEE, 6, 16368, 200, 4, 100, int(ResetCause.BROWN_OUT))
    _, reply = session.receive(board.send(rebooted), t + 0.01)
    [_, (seq, config)] = board.got(reply)
    assert isinstance(config, BoardConfig)
    events, _ = session.receive(board.send(Ack(seq, MsgType.CONFIG)), t + 0.02)
    assert any(isinstance(e, LinkReady) for e in events)


@pytest.mark.parametrize("age_s", [1.0, 60.0])
def test_a_reboot_while_ready_announced_by_identify_is_handshaken_again_at_any_age(
    age_s: float,
) -> None:
    session, board = Session(handshake_timeout_s=5.0), Board()
    _ready_and_streaming(session, board, age_s)
    t = age_s + 0.005
    boot = Identify(1, 0xC0FFEE, 6, 16368, 200, 4, 100, int(ResetCause.BROWN_OUT))
    events, reply = session.receive(board.send(boot), t)  # unsolicited: it reset
    assert events == [BoardIdentified(boot, rebooted=True)]
    assert session.state is LinkState.HANDSHAKING
    # The deadline counts from the reboot, not from the connection's start.
    assert not session.handshake_expired(t + 4.9)
    assert session.handshake_expired(t + 5.1)
    _answer_handshake(session, board, reply, t)
    assert session.state.value == "ready"
    stats = session.stats_dict()
    assert stats["reboots"] == 1
    assert stats["last_reset_cause"] == "BROWN_OUT"  # the real cause, kept
    assert stats["board_silences"] == 0


@pytest.mark.parametrize("age_s", [1.0, 60.0])
def test_a_reboot_found_by_config_refused_not_armed_is_handshaken_again_at_any_age(
    age_s: float,
) -> None:
    session, board = Session(handshake_timeout_s=5.0), Board()
    _ready_and_streaming(session, board, age_s)
    t = age_s + 0.005
    [(seq, _)] = board.got(session.reconfigure(BoardConfig(sample_rate_hz=100), t))
    events, reply = session.receive(
        board.send(Nack(seq, MsgType.CONFIG, NackCode.NOT_ARMED)), t + 0.001
    )
    assert any(isinstance(e, BoardIdentified) and e.rebooted for e in events)
    assert session.state is LinkState.HANDSHAKING
    assert not session.handshake_expired(t + 4.9)
    _answer_handshake(session, board, reply, t)
    assert session.stats.reboots == 1
    assert session.stats_dict()["last_reset_cause"] == "BROWN_OUT"


def test_a_silence_is_counted_once_resolved_and_a_reboot_is_not_a_silence() -> None:
    session, board = Session(), Board()
    _ready_and_streaming(session, board, 2.0)
    reply = session.restart(3.0)  # silent: handshake again on the same port
    assert session.stats_dict()["board_silences"] == 1  # provisional until it speaks
    _answer_handshake(session, board, reply, 3.0)
    session.receive(board.send(telemetry(100_000)), 3.1)  # its clock went back: rebooted
    stats = session.stats_dict()
    assert (stats["reboots"], stats["board_silences"]) == (1, 0)
    reply = session.restart(5.0)
    assert [m.TYPE for _, m in board.got(reply)] == [MsgType.HELLO]
    _, reply = session.receive(board.send(identify()), 5.01)
    [_, (seq, _)] = board.got(reply)
    session.receive(board.send(Ack(seq, MsgType.CONFIG)), 5.02)
    session.receive(board.send(telemetry(200_000)), 5.1)  # its clock went on: only quiet
    stats = session.stats_dict()
    assert (stats["reboots"], stats["board_silences"]) == (1, 1)


def test_a_refused_board_is_handshaken_when_it_announces_a_version_we_speak() -> None:
    session, board = Session(), Board()
    session.poll(0.0)
    _, reply = session.receive(board.send(identify(version=2)), 0.01)
    assert session.state is LinkState.REFUSED
    assert reply == b""
    assert not session.handshake_expired(100.0)  # refused: no deadline, the port stays open
    # Reflashed, it boots and announces version 1: handshaken on the same port.
    _, reply = session.receive(board.send(identify()), 100.0)
    assert session.state.value == "configuring"
    assert [m.TYPE for _, m in board.got(reply)][-1] is MsgType.CONFIG


def test_a_board_with_fewer_channels_than_the_robot_uses_is_refused_before_config() -> None:
    """protocol.md R-CHANNELS: a board without a channel the robot needs is never driven."""
    nine = BoardConfig(soft_min=(0,) * 9, soft_max=(16368,) * 9)
    session, board = Session(board_config=nine), Board()
    session.poll(0.0)
    events, reply = session.receive(board.send(identify()), 0.01)  # an Uno: six channels
    [refused] = events
    assert isinstance(refused, BoardRefused)
    assert isinstance(refused.error, ChannelCountMismatchError)
    assert (refused.error.expected, refused.error.reported) == (9, 6)
    assert "channel 8" in str(refused.error)
    assert session.state is LinkState.REFUSED
    assert not [m for _, m in board.got(reply) if m.TYPE is MsgType.CONFIG]
    with pytest.raises(LocalProtocolError):
        session.motor([0] * 9)


def test_a_board_with_more_channels_gets_config_and_motor_padded_to_its_count() -> None:
    """protocol.md R-CHANNELS: IDENTIFY.channel_count is used: nine cables on a Mega (12)."""
    nine = BoardConfig(soft_min=(10,) * 9, soft_max=(16000,) * 9, invert_mask=0b100000001)
    session, board = Session(board_config=nine), Board()
    board.rx = FrameDecoder(Direction.HOST_TO_BOARD, channels=12)
    session.poll(0.0)
    mega = Identify(1, 0xC0FFEE, 12, 16368, 200, 4, 100, 1)
    _, reply = session.receive(board.send(mega), 0.01)
    [(_, _hello), (seq, config)] = board.got(reply)
    assert isinstance(config, BoardConfig)
    assert config.channels() == 12
    assert config.soft_min == (10,) * 9 + (0,) * 3  # the unused channels: widest window
    assert config.soft_max == (16000,) * 9 + (16368,) * 3
    assert config.invert_mask == 0b100000001
    events, _ = session.receive(board.send(Ack(seq, MsgType.CONFIG)), 0.02)
    assert any(isinstance(e, LinkReady) for e in events)
    [(_, motor)] = board.got(session.motor(list(range(1, 10))))
    assert motor.duty == (*range(1, 10), 0, 0, 0)  # type: ignore[union-attr]
    with pytest.raises(LocalProtocolError, match="13 duties for a board of 12 channels"):
        session.motor([0] * 13)  # more duties than the board has channels: the caller's bug
    tele = Telemetry(1000, tuple(range(12)), (0,) * 12, 4, 0, 0, 0)
    events, _ = session.receive(board.send(tele), 0.03)
    [sample] = [e for e in events if isinstance(e, TelemetrySample)]
    assert sample.telemetry.raw == tuple(range(12))  # decoded with the board's count
    new_limits = BoardConfig(soft_min=(20,) * 9, soft_max=(15000,) * 9)
    [(_, again)] = board.got(session.reconfigure(new_limits, 0.04))
    assert isinstance(again, BoardConfig)
    assert again.soft_min == (20,) * 9 + (0,) * 3


def test_nine_channel_session_speaks_nine_channel_frames() -> None:
    nine = BoardConfig(soft_min=(0,) * 9, soft_max=(16368,) * 9)
    session = Session(board_config=nine)
    board = Board()
    board.rx = FrameDecoder(Direction.HOST_TO_BOARD, channels=9)
    session.poll(0.0)
    ident = Identify(1, 0xC0FFEE, 9, 16368, 200, 4, 100, 1)
    _, reply = session.receive(board.send(ident), 0.01)
    [(_, _hello), (seq, config)] = board.got(reply)
    assert config == nine
    events, _ = session.receive(board.send(Ack(seq, MsgType.CONFIG)), 0.02)
    assert any(isinstance(e, LinkReady) for e in events)
    tele = Telemetry(1000, (8184,) * 9, (0,) * 9, 4, 0x1FF, 0, 0)
    events, _ = session.receive(board.send(tele), 0.03)
    assert [e.telemetry.raw for e in events if hasattr(e, "telemetry")] == [(8184,) * 9]
    [(_, motor)] = board.got(session.motor(list(range(9))))
    assert motor.duty == tuple(range(9))  # type: ignore[union-attr]
