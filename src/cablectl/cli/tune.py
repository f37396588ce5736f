"""``cablectl tune --axis N``: relay-feedback auto-tune of one axis, with a step-response plot.

On the robot (default) it asks the daemon to run the relay experiment — the daemon API
method ``tune_axis {"axis", "relay_duty_permille", "hysteresis_mm", "cycles", "board"}``
(``--axis`` is the output channel of ``--board``, board 0 by default: on a robot of one
board, the axis as before), which returns the recorded trace ``{"time_s": […],
"position_mm": […], "duty": […], "setpoint_mm": S}`` and the axis it ran on (its index in
the robot's cable order, the key of ``control.axis_gains``, and its cable's name) — and
analyses it here (:mod:`cablectl.motion.tune`). With
``--simulate`` the experiment runs on the control core's plant model instead (no
daemon). Either way it proposes gains (``--rule``, Tyreus–Luyben by default), compares
the step response of the proposed and the shipped default gains on the plant model
(rise time, overshoot, settling) and writes the plot to ``--plot``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
from typing import Any

from cablectl.client import CablectlClient, default_socket
from cablectl.control.pid import PidGains
from cablectl.errors import UsageError
from cablectl.motion.tune import (
    RULES,
    RelayResult,
    StepFigures,
    Trace,
    TuningRule,
    analyse_relay_trace,
    plot_step_responses,
    simulate_relay,
    simulate_step,
)
from cablectl.protocol import MAX_CHANNELS

__all__ = ["register", "relay_from_reply"]


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``tune``."""
    p = subparsers.add_parser("tune", help="relay-feedback auto-tune of one axis")
    p.add_argument(
        "--axis", type=int, required=True, help="output channel of --board (0-5 on an Uno)"
    )
    p.add_argument(
        "--board",
        type=int,
        default=0,
        help="the board of a robot of several (default 0; not with --simulate)",
    )
    p.add_argument("--simulate", action="store_true", help="on the plant model, no daemon")
    p.add_argument("--relay-duty", type=float, default=400.0, help="relay amplitude, ‰")
    p.add_argument("--hysteresis-mm", type=float, default=0.1, help="relay hysteresis, mm")
    p.add_argument("--cycles", type=int, default=6, help="limit-cycle periods to average")
    p.add_argument("--rule", choices=sorted(RULES), default="tyreus_luyben")
    p.add_argument("--step-mm", type=float, default=0.5, help="step of the response check, mm")
    p.add_argument("--plot", default="tune.png", help="PNG of the step responses ('' : none)")
    p.add_argument("--seed", type=int, default=0, help="noise seed of --simulate")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument(
        "--socket",
        metavar="PATH",
        default=None,
        help="daemon socket (default: $CABLECTL_SOCKET or /run/cablectl/cablectl.sock)",
    )
    p.set_defaults(handler=_tune)


def relay_from_reply(reply: dict[str, Any], args: argparse.Namespace) -> tuple[RelayResult, Trace]:
    """Analyse the daemon's ``tune_axis`` trace."""
    import numpy as np

    try:
        t = np.asarray(reply["time_s"], dtype=float)
        x = np.asarray(reply["position_mm"], dtype=float)
        d = np.asarray(reply.get("duty", [0.0] * len(t)), dtype=float)
        setpoint = float(reply["setpoint_mm"])
    except (KeyError, TypeError, ValueError) as exc:
        raise UsageError(f"the daemon's tune_axis reply is not a relay trace: {exc}") from None
    result = analyse_relay_trace(
        t.tolist(),
        x.tolist(),
        setpoint_mm=setpoint,
        relay_duty_permille=args.relay_duty,
        hysteresis_mm=args.hysteresis_mm,
        cycles=args.cycles,
    )
    return result, Trace(t, x, x, d)


def _fig_dict(f: StepFigures) -> dict[str, float]:
    return {
        "rise_time_s": f.rise_time_s,
        "overshoot_mm": f.overshoot_mm,
        "overshoot_percent": f.overshoot_percent,
        "settling_time_s": f.settling_time_s,
        "final_error_mm": f.final_error_mm,
    }


def _tune(args: argparse.Namespace) -> int:
    if not 0 <= args.axis < MAX_CHANNELS:
        raise UsageError(f"--axis must be a channel 0-{MAX_CHANNELS - 1}")
    if not 0 <= args.board < 16:
        raise UsageError("--board must be 0-15")
    if args.simulate and args.board:
        raise UsageError("--simulate runs on the plant model, which has no boards: no --board")
    axis = args.axis
    where = f"axis {axis}"
    wired: dict[str, Any] = {}
    if args.simulate:
        result, relay = simulate_relay(
            args.axis,
            relay_duty_permille=args.relay_duty,
            hysteresis_mm=args.hysteresis_mm,
            cycles=args.cycles,
            seed=args.seed,
        )
    else:

        async def call() -> dict[str, Any]:
            async with await CablectlClient.connect(args.socket or default_socket()) as client:
                return await client.tune_axis(
                    args.axis,
                    relay_duty_permille=args.relay_duty,
                    hysteresis_mm=args.hysteresis_mm,
                    cycles=args.cycles,
                    board=args.board,
                )

        reply = asyncio.run(call())
        result, relay = relay_from_reply(reply, args)
        axis = int(reply.get("axis", args.axis))
        wired = {k: reply[k] for k in ("cable", "board", "channel") if k in reply}
        if "cable" in reply:
            where = (
                f"axis {axis} = {reply['cable']} on board {reply.get('board', args.board)} "
                f"channel {reply.get('channel', args.axis)}"
            )
    rule: TuningRule = args.rule
    default = PidGains()
    proposed = result.gains(rule, default)
    f_def, t_def = simulate_step(default, axis=args.axis, step_mm=args.step_mm, seed=args.seed)
    f_new, t_new = simulate_step(proposed, axis=args.axis, step_mm=args.step_mm, seed=args.seed)
    if args.plot:
        plot_step_responses(
            args.plot,
            [("shipped default", t_def, f_def), (f"proposed ({rule})", t_new, f_new)],
            relay,
        )
    report = {
        "axis": axis,
        **wired,
        "source": "plant model" if args.simulate else "daemon tune_axis",
        "relay": result.as_dict(),
        "rule": rule,
        "proposed": {"kp": proposed.kp, "ki": proposed.ki, "kd": proposed.kd},
        "default": {"kp": default.kp, "ki": default.ki, "kd": default.kd},
        "step_mm": args.step_mm,
        "step_response_on_model": {"default": _fig_dict(f_def), "proposed": _fig_dict(f_new)},
        "plot": args.plot or None,
    }
    if args.json:
        print(json.dumps(report))
        return 0
    print(
        f"{where} ({report['source']}): limit cycle {result.amplitude_mm:.3f} mm,"
        f" period {result.period_s * 1e3:.0f} ms -> Ku {result.ultimate_gain:.0f} ‰/mm"
    )
    print(f"{'gains':>16}  {'kp':>8}  {'ki':>8}  {'kd':>7}")
    for name, g in (("shipped default", default), (f"{rule}", proposed)):
        print(f"{name:>16}  {g.kp:8.1f}  {g.ki:8.1f}  {g.kd:7.1f}")
    print(f"step response of {args.step_mm:g} mm on the plant model (true position):")
    for name, f in (("shipped default", f_def), ("proposed", f_new)):
        print(
            f"{name:>16}  rise {f.rise_time_s * 1e3:5.0f} ms  overshoot {f.overshoot_mm:.3f} mm"
            f" ({f.overshoot_percent:.0f} %)  settling {f.settling_time_s * 1e3:5.0f} ms"
        )
    print(
        f"[control.axis_gains.{axis}] kp = {proposed.kp:.1f}, ki = {proposed.ki:.1f},"
        f" kd = {proposed.kd:.1f}"
    )
    if args.plot:
        print(f"plot: {args.plot}")
    return 0
