"""Trajectories and auto-tune through the daemon (deterministic clock, judged on the truth)."""

from __future__ import annotations

import asyncio
import math
from typing import Any

import numpy as np
import pytest
from daemon_rig import Rig

from cablectl.daemon import controller as controller_module
from cablectl.daemon import diagnostics as diagnostics_module
from cablectl.errors import ApiError
from cablectl.rpc import ErrorCode


@pytest.fixture
def backend() -> str:
    """The model board: these judge the daemon's motion, not the board."""
    return "model"


def rotating_bend(period_s: float, n: int = 41, kappa: float = 2.0) -> list[dict[str, Any]]:
    """Segment 1 bent at ``kappa`` with its direction turning once in ``period_s``."""
    return [
        {
            "t_s": period_s * k / (n - 1),
            "arcs": [[kappa, 2 * math.pi * k / (n - 1) - math.pi], [0.0, 0.0]],
        }
        for k in range(n)
    ]


@pytest.mark.slow
async def test_a_trajectory_runs_on_the_board_clock_and_tracks(ideal_fast_rig: Rig) -> None:
    rig = ideal_fast_rig
    reply = await rig.client.follow_trajectory({"points": rotating_bend(30.0)})
    assert reply["points"] == 41
    assert reply["duration_s"] == pytest.approx(30.0)
    start_us = reply["start_board_time_us"]
    assert start_us > 0
    errors: list[float] = []
    waiting = asyncio.create_task(rig.client.wait_until_arrived(120))
    while not waiting.done():
        status = await rig.client.get_status()
        progress = status["trajectory"]
        truth = rig.emulator.truth()
        if progress and 1.0 < progress["elapsed_s"] < progress["duration_s"]:
            errors.append(max(abs(e) for e in progress["tracking_error_mm"]))
        del truth
        await asyncio.sleep(0.05)
    done = waiting.result()
    assert done["arrived"] is True
    final = done["status"]["trajectory"]
    assert final["done"] is True
    assert final["point_index"] == 40
    assert errors, "no progress seen"
    assert max(final["max_abs_error_mm"]) < 0.3  # measured, after the first second
    assert float(np.sqrt(np.mean(np.square(final["rms_error_mm"])))) < 0.1


async def test_a_trajectory_faster_than_the_actuators_is_refused(ideal_fast_rig: Rig) -> None:
    with pytest.raises(ApiError) as info:
        await ideal_fast_rig.client.follow_trajectory({"points": rotating_bend(10.0)})
    assert info.value.code == ErrorCode.OUT_OF_RANGE
    data = info.value.data
    assert isinstance(data, dict)
    assert data["point_index"] == 0


async def test_stop_cancels_a_running_trajectory(ideal_fast_rig: Rig) -> None:
    rig = ideal_fast_rig
    await rig.client.follow_trajectory({"points": rotating_bend(30.0)})
    await asyncio.sleep(0.2)
    await rig.client.stop()
    done = await rig.client.wait_until_arrived(30)
    assert done["arrived"] is False
    status = done["status"]
    assert status["trajectory"] is None or status["trajectory"]["cancelled"] or not status["moving"]


async def test_a_relay_experiment_that_does_not_end_in_time_is_a_timeout_and_is_stopped(
    ideal_fast_rig: Rig, monkeypatch: pytest.MonkeyPatch
) -> None:
    rig = ideal_fast_rig
    monkeypatch.setattr(diagnostics_module, "MAX_TUNE_S", 0.05)  # the experiment takes longer
    with pytest.raises(ApiError) as info:
        await rig.client.tune_axis(axis=0, cycles=6)
    assert info.value.code == ErrorCode.TIMEOUT
    data = info.value.data
    assert isinstance(data, dict)
    assert data == {"axis": 0, "stopped": True}
    status = await rig.client.get_status()
    assert status["moving"] is False
    assert status["mode"] == "idle"
    before = [a["position_mm"] for a in status["axes"]]
    await rig.sleep_emulated(1.0)
    after = [a["position_mm"] for a in (await rig.client.get_status())["axes"]]
    assert after == pytest.approx(before, abs=0.2)  # the relay does not go on


async def test_tune_axis_records_a_relay_limit_cycle(ideal_fast_rig: Rig) -> None:
    trace = await ideal_fast_rig.client.tune_axis(axis=0, cycles=3)
    assert trace["ended"] == "completed"
    duties = set(trace["duty"])
    assert {d for d in duties if d} == {-400, 400}
    positions = trace["position_mm"]
    assert max(positions) - min(positions) > 0.05  # it oscillated around the setpoint


async def test_a_trajectory_replaces_a_running_move(ideal_fast_rig: Rig) -> None:
    """The running move is cancelled by the trajectory: that is not the trajectory's end."""
    rig = ideal_fast_rig
    await rig.client.set_arcs([(3.0, 1.0), (0.0, 0.0)])  # several seconds of motion
    reply = await rig.client.follow_trajectory({"points": rotating_bend(30.0)})
    assert reply["start_board_time_us"] > 0
    async with asyncio.timeout(30.0):  # the published state follows the event shortly
        while (status := await rig.client.get_status())["trajectory"] is None:  # noqa: ASYNC110
            await asyncio.sleep(0.01)
    assert status["trajectory"] is not None
    assert status["trajectory"]["cancelled"] is False
    await rig.client.stop()


async def test_a_trajectory_stopped_during_its_lead_in_is_refused(ideal_fast_rig: Rig) -> None:
    rig = ideal_fast_rig
    points = [{**p, "arcs": [[2.0, p["arcs"][0][1]], [3.0, 0.0]]} for p in rotating_bend(40.0)]
    request = asyncio.create_task(rig.client.follow_trajectory({"points": points}))
    async with asyncio.timeout(30.0):  # until the lead-in move (to its far first point) runs
        while not (await rig.client.get_status())["moving"]:  # noqa: ASYNC110
            await asyncio.sleep(0.005)
    await rig.client.stop()
    with pytest.raises(ApiError) as info:
        await request
    assert info.value.code == ErrorCode.REJECTED
    assert "cancelled before it started" in info.value.message


async def test_a_ten_minute_trajectory_is_accepted_runs_and_is_stopped(
    ideal_fast_rig: Rig,
) -> None:
    """Its 60,001-row table (5.8 MB) crosses to the real-time process (issue 19)."""
    rig = ideal_fast_rig
    # From the straight rest shape (no lead-in move), segment 1 bending up and back down
    # while its direction turns: 41 points over 600 s.
    points = [
        {
            "t_s": 15.0 * k,
            "arcs": [[2.0 * math.sin(math.pi * k / 40), 2 * math.pi * k / 40], [0.0, 0.0]],
        }
        for k in range(41)
    ]
    # Generous: building and sending the 5.8 MB table takes a while on a loaded machine.
    reply = await rig.client.rpc.call("follow_trajectory", {"points": points}, timeout=120.0)
    assert reply["duration_s"] == pytest.approx(600.0)
    first = (await rig.client.get_status())["trajectory"]
    await rig.sleep_emulated(3.0)
    status = await rig.client.get_status()
    progress = status["trajectory"]
    assert status["realtime"]["alive"] is True
    assert progress["duration_s"] == pytest.approx(600.0)
    assert progress["elapsed_s"] > first["elapsed_s"]
    assert progress["done"] is False
    assert max(abs(e) for e in progress["tracking_error_mm"]) < 0.5  # following it
    await rig.client.stop()
    done = await rig.client.wait_until_arrived(30)
    assert done["arrived"] is False
    assert done["status"]["trajectory"]["cancelled"] is True


async def test_a_trajectory_longer_than_the_limit_is_refused_naming_the_first_point_beyond(
    ideal_fast_rig: Rig,
) -> None:
    points = rotating_bend(1800.0 * 41 / 40, n=42)  # the last point is past 1800 s
    with pytest.raises(ApiError) as info:
        await ideal_fast_rig.client.follow_trajectory({"points": points})
    assert info.value.code == ErrorCode.OUT_OF_RANGE
    assert isinstance(info.value.data, dict)
    assert info.value.data["point_index"] == 41
    assert "limit" in info.value.data["reason"]


async def test_get_status_after_a_reply_shows_what_it_replied(ideal_fast_rig: Rig) -> None:
    """protocol.md §2.4, read-your-writes: no retry loop needed after a command's reply.

    ``follow_trajectory`` replies on the real-time process's "started" event, which comes
    before the state that shows the trajectory: the status read next lacked it (seen on a
    busy machine) until get_status waited for that state.
    """
    rig = ideal_fast_rig
    for k in range(3):
        points = [
            {"t_s": 0.0, "arcs": [[0.0, 0.0], [0.0, 0.0]]},
            {"t_s": 4.0, "arcs": [[0.3 + 0.1 * k, 0.5], [0.0, 0.0]]},
        ]
        reply = await rig.client.follow_trajectory({"points": points})
        status = await rig.client.get_status()
        progress = status["trajectory"]
        assert progress is not None, f"try {k}: follow_trajectory started, status shows none"
        assert progress["duration_s"] == pytest.approx(reply["duration_s"])
        assert not progress["done"]
        assert (await rig.client.wait_until_arrived(60))["arrived"] is True
        await rig.client.set_arcs([(0.0, 0.0), (0.0, 0.0)])
        targets = [a["target_mm"] for a in (await rig.client.get_status())["axes"]]
        done = await rig.client.wait_until_arrived(60)
        assert done["arrived"] is True
        assert targets == pytest.approx([a["target_mm"] for a in done["status"]["axes"]])


async def test_a_trajectory_that_does_not_start_in_time_is_a_timeout_and_is_stopped(
    ideal_fast_rig: Rig, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Seen in the soak at load 20: the start never came within its limit, and the client got
    an internal error with a traceback. Now: TIMEOUT, and the lead-in it set off is stopped."""
    rig = ideal_fast_rig
    monkeypatch.setattr(controller_module, "TRAJECTORY_START_SLACK_S", -1e6)  # expires at once
    points = [{**p, "arcs": [[2.0, p["arcs"][0][1]], [3.0, 0.0]]} for p in rotating_bend(40.0)]
    with pytest.raises(ApiError) as info:
        await rig.client.follow_trajectory({"points": points})
    assert info.value.code == ErrorCode.TIMEOUT
    assert "did not start" in info.value.message
    data = info.value.data
    assert isinstance(data, dict)
    assert data["stopped"] is True
    done = await rig.client.wait_until_arrived(30)
    assert done["arrived"] is False
    status = done["status"]
    assert status["moving"] is False
    assert status["last_move"]["cancelled"] is True
    # and the trajectory does not go on after the error reply (its lead-in alone is tens of
    # mm): the axes hold where the stop left them, within the hold loop's settling
    before = [a["position_mm"] for a in (await rig.client.get_status())["axes"]]
    await rig.sleep_emulated(2.0)
    after = [a["position_mm"] for a in (await rig.client.get_status())["axes"]]
    assert after == pytest.approx(before, abs=0.5)
