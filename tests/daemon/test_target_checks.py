"""The daemon's target checks are the kinematics' definition of a valid configuration."""

from __future__ import annotations

import numpy as np
import pytest

from cablectl.daemon.config import DaemonConfig
from cablectl.daemon.controller import Controller
from cablectl.errors import InvalidLengthsError, RpcError
from cablectl.kinematics import arcs_to_actuator_lengths, check_lengths, within_limits
from cablectl.rpc import OUT_OF_RANGE, UNREACHABLE


def _kinematics_rule(lengths_mm: np.ndarray, config: DaemonConfig) -> str | None:
    try:
        check_lengths(
            lengths_mm * 1e-3,
            config.geometry,
            config.limits.arc_length_tolerance_mm * 1e-3,
            stroke=False,
            tol=1e-9,
        )
    except InvalidLengthsError as exc:
        return exc.kind
    return None


def _daemon_rule(controller: Controller, lengths_mm: np.ndarray) -> tuple[str | None, int | None]:
    try:
        controller.check_lengths(lengths_mm.tolist())
    except RpcError as exc:
        data = exc.data if isinstance(exc.data, dict) else {}
        return str(data.get("rule", "stroke")), exc.code
    return None, None


def test_daemon_and_kinematics_refuse_the_same_lengths_for_the_same_reason() -> None:
    config = DaemonConfig()
    controller = Controller(config)
    rng = np.random.default_rng(20261215)
    seen: dict[str | None, int] = {}
    for _ in range(600):
        arcs = np.zeros((2, 3))
        arcs[:, 0] = config.geometry.arrays.rest_length_m
        arcs[:, 1] = (
            rng.uniform(0.0, 1.3, 2)
            * np.array([g.max_bend_rad for g in config.geometry.segments])
            / arcs[:, 0]
        )
        arcs[:, 2] = rng.uniform(-np.pi, np.pi, 2)
        lengths = arcs_to_actuator_lengths(arcs, config.geometry) * 1e3
        lengths = lengths + rng.normal(0.0, 1.2, 6) * (rng.random(6) < 0.5)
        rule, code = _daemon_rule(controller, lengths)
        if rule == "stroke":  # the daemon's own actuator map and end-stop margin
            assert code == OUT_OF_RANGE
            continue
        assert rule == _kinematics_rule(lengths, config), lengths
        if rule in ("stretch", "sections"):
            assert code == UNREACHABLE
        elif rule == "bend":
            assert code == OUT_OF_RANGE
        seen[rule] = seen.get(rule, 0) + 1
        if rule is None:
            # accepted lengths are a configuration within_limits accepts too (the daemon's
            # stroke, with its end-stop margin, lies inside the geometry's)
            recovered = check_lengths(lengths * 1e-3, config.geometry, stroke=False, tol=1e-9)
            assert within_limits(recovered, config.geometry, tol=1e-9)
    # the sample exercises every verdict
    assert seen.get(None, 0) > 50
    assert seen.get("stretch", 0) > 20
    assert seen.get("bend", 0) > 20


def test_slack_cables_are_refused_with_the_nearest_valid_lengths_in_mm() -> None:
    controller = Controller(DaemonConfig())
    with pytest.raises(RpcError) as exc:
        controller.check_lengths([205.0, 205.0, 205.0, 420.0, 420.0, 420.0])  # all paid out
    assert exc.value.code == UNREACHABLE
    data = exc.value.data
    assert isinstance(data, dict)
    assert data["rule"] == "stretch"
    assert data["segment"] == 1
    assert data["arc_length_mm"] == pytest.approx(205.0)
    assert data["rest_length_mm"] == pytest.approx(200.0)
    assert "slack" in str(exc.value)
    nearest = data["nearest_lengths_mm"]
    assert nearest == pytest.approx([200.0, 200.0, 200.0, 420.0, 420.0, 420.0], abs=1e-6)
    controller.check_lengths(nearest)  # and those are accepted
