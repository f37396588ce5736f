"""Bring-up commands: ``jog`` (one actuator, a little) and ``check-wiring``.

``check-wiring`` pulses each board output in turn, open loop and at a low duty (the daemon's
``pulse_axis``), forth then back, and watches which sensor moves and which way. It reports
the channel map and the signs it found against the configured ones (the map must be the
identity: output i drives the actuator of sensor i; ``control.duty_sign[i]`` says which way
a positive duty moves it) and exits 1 on any mismatch: the position loops must not drive a
robot whose channels are swapped or whose motor runs the other way (the loop would run away).
When everything matches, a closed-loop move puts the cables back at their starting lengths.
``--write-config FILE`` writes the daemon configuration with ``control.duty_sign`` corrected;
swapped channels have no configuration fix (rewire them), so then nothing is written.

Axes are numbered 1…C (one per cable) as in ``cablectl status``. Each axis's output is
pulsed where the robot description wires it, ``(board, channel)`` (on today's robot board 0,
channel = axis − 1), and the report names every axis's cable, board and channel.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cablectl.cli._common import add_client_args, finite, positive_finite, run_client
from cablectl.cli.client import arrival_verdict, format_status
from cablectl.client import CablectlClient
from cablectl.daemon.config import DaemonConfig
from cablectl.errors import ApiError, CablectlError, UsageError

AXES = 6
"""Today's robot's axis count; the commands take the daemon's (one per cable)."""
_MAX_AXES = 64
#: Largest ``jog --mm`` without ``--force``, mm.
JOG_MAX_MM = 2.0
#: Largest ``jog --mm`` even with ``--force``, mm (the backbone check refuses more anyway).
JOG_FORCE_MAX_MM = 10.0
#: Default and largest ``jog --speed-mm-s``: the cable's peak speed, mm/s (full drive is 5.7).
JOG_SPEED_MM_S = 1.0
JOG_MAX_SPEED_MM_S = 5.0
#: Knots of a jog's trajectory (a smoothstep in time through them, cubic in between).
JOG_KNOTS = 40
#: A pulse must move its sensor at least this far to count, mm: well above the difference of
#: two noisy readings (0.07 mm rms for the emulator's SoftPots; the default pulse moves 0.6 mm+).
MIN_TRAVEL_MM = 0.3
#: Another sensor moving more than this fraction of the main one (and more than
#: MIN_TRAVEL_MM) is noted as a possible coupling.
CROSSTALK = 0.3


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``jog`` and ``check-wiring``."""
    p = subparsers.add_parser(
        "jog",
        help="move one actuator a little (its cable length by --mm)",
        description="Change one cable's length by a few mm, slowly (a timed trajectory whose "
        "peak speed is --speed-mm-s, starting and ending at rest), the other cables held at "
        "their current targets (or measured lengths). The daemon checks every point of it "
        "(stroke, backbone, bend) before anything moves. Exit status as for move.",
    )
    add_client_args(p)
    p.add_argument("--axis", type=_axis, required=True, help="axis (cable) 1…C")
    p.add_argument(
        "--mm",
        type=finite("mm"),
        required=True,
        help=f"change of its cable length, mm (|D| <= {JOG_MAX_MM:g} unless --force)",
    )
    p.add_argument(
        "--speed-mm-s",
        type=positive_finite("mm/s", upper=JOG_MAX_SPEED_MM_S),
        default=JOG_SPEED_MM_S,
        help=f"peak cable speed, mm/s (default {JOG_SPEED_MM_S:g}, at most "
        f"{JOG_MAX_SPEED_MM_S:g}; full drive is 5.7)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help=f"allow up to {JOG_FORCE_MAX_MM:g} mm (the daemon's target checks still apply)",
    )
    p.add_argument(
        "--timeout", type=positive_finite("s", upper=600.0), default=60.0, help="wait, s"
    )
    p.set_defaults(handler=_jog)

    p = subparsers.add_parser(
        "check-wiring",
        help="pulse each output, report which sensor moves which way (bring-up)",
        description=__doc__.split("\n\n")[1].replace("``", "") if __doc__ else None,
    )
    add_client_args(p)
    p.add_argument(
        "--duty-permille",
        type=int,
        default=300,
        help="pulse duty, per mille of full drive (default 300; the daemon allows up to 500)",
    )
    p.add_argument(
        "--duration-s",
        type=positive_finite("s", upper=2.0),
        default=0.5,
        help="pulse length, s (default 0.5)",
    )
    p.add_argument(
        "--write-config",
        metavar="FILE",
        help="write the daemon configuration with control.duty_sign corrected to FILE",
    )
    p.set_defaults(handler=_check_wiring)


def _axis(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an axis number: {text!r} (1…C)") from None
    if not 1 <= value <= _MAX_AXES:
        raise argparse.ArgumentTypeError(f"axis must be 1…C (one per cable), got {value}")
    return value


# -- jog -----------------------------------------------------------------------------------------


def jog_lengths(status: dict[str, Any], axis: int, delta_mm: float) -> list[float]:
    """The cable lengths (mm) of a jog: each axis's target (or measurement), one changed."""
    lengths: list[float] = []
    for i, a in enumerate(status.get("axes") or []):
        held = a.get("target_mm") if isinstance(a, dict) else None
        if held is None and isinstance(a, dict):
            held = a.get("measured_mm")
        if not isinstance(held, int | float) or not math.isfinite(held):
            raise CablectlError(f"axis {i + 1} has no measured length; cannot jog (link down?)")
        lengths.append(float(held))
    if not lengths:
        raise CablectlError("the daemon's status has no axes; cannot jog")
    if not 1 <= axis <= len(lengths):
        raise CablectlError(f"the robot has axes 1…{len(lengths)}; no axis {axis}")
    lengths[axis - 1] += delta_mm
    return lengths


def jog_trajectory(
    start_mm: Sequence[float], goal_mm: Sequence[float], speed_mm_s: float
) -> dict[str, Any]:
    """``follow_trajectory`` params from ``start_mm`` to ``goal_mm`` at a peak speed, mm/s.

    A smoothstep ``3u² − 2u³`` in time (at rest at both ends, peak speed 1.5 × mean), so its
    duration is ``1.5 · max|goal − start| / speed_mm_s``.
    """
    travel = max(abs(g - s) for s, g in zip(start_mm, goal_mm, strict=True))
    if not travel > 0.0:
        raise UsageError("a jog needs a non-zero change")
    duration_s = 1.5 * travel / speed_mm_s
    points = []
    for k in range(JOG_KNOTS + 1):
        u = k / JOG_KNOTS
        blend = u * u * (3.0 - 2.0 * u)
        lengths = [s + (g - s) * blend for s, g in zip(start_mm, goal_mm, strict=True)]
        points.append({"t_s": duration_s * u, "lengths_mm": lengths})
    return {"points": points, "interpolation": "cubic"}


def _jog(args: argparse.Namespace) -> int:
    limit = JOG_FORCE_MAX_MM if args.force else JOG_MAX_MM
    if args.mm == 0 or abs(args.mm) > limit:
        hint = "" if args.force else f" (--force allows up to {JOG_FORCE_MAX_MM:g} mm)"
        raise UsageError(f"--mm must be non-zero and at most {limit:g} mm in size{hint}")

    async def body(client: CablectlClient) -> int:
        start = jog_lengths(await client.get_status(), args.axis, 0.0)
        lengths = list(start)
        lengths[args.axis - 1] += args.mm
        reply = await client.follow_trajectory(jog_trajectory(start, lengths, args.speed_mm_s))
        print(
            f"jog: axis {args.axis} cable {args.mm:+.3f} mm to {lengths[args.axis - 1]:.3f} mm "
            f"at up to {args.speed_mm_s:g} mm/s in {reply.get('duration_s', 0.0):.1f} s "
            "(the others held)"
        )
        done = await client.wait_until_arrived(args.timeout)
        print(format_status(done.get("status") or {}))
        code, verdict = arrival_verdict(done, args.timeout)
        print(f"jog: {verdict}", file=sys.stdout if code == 0 else sys.stderr)
        return code

    return run_client(args, body)


# -- check-wiring ------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Output:
    """Where one axis's actuator is wired: its cable, board and channel."""

    cable: str
    board: int
    channel: int

    def __str__(self) -> str:
        return f"{self.cable} on board {self.board} channel {self.channel}"


def outputs_of(robot: dict[str, Any]) -> tuple[Output, ...]:
    """Per axis (cable order) where it is wired, from ``get_robot``'s description."""
    out = []
    for c in robot.get("cables") or []:
        actuator = c.get("actuator") or {}
        out.append(Output(str(c["name"]), int(actuator.get("board", 0)), int(actuator["channel"])))
    return tuple(out)


@dataclass(frozen=True, slots=True)
class ChannelFinding:
    """What pulsing one output showed (axes 1…C)."""

    axis: int
    sensor: int | None
    """The axis whose sensor moved (None: none moved clearly)."""
    sign: int | None
    """+1 if a positive duty raised that sensor's position, -1 if it lowered it."""
    travel_mm: float | None
    """How far that sensor moved during the positive pulse, mm."""
    configured_sign: int
    note: str = ""
    output: Output | None = None
    """Where the pulsed output is wired (None: board 0, channel = axis − 1)."""

    @property
    def ok(self) -> bool:
        """Whether it matches the configuration (its own sensor, the configured sign)."""
        return self.sensor == self.axis and self.sign == self.configured_sign


@dataclass(frozen=True, slots=True)
class WiringReport:
    """The channel map and signs found, against the configured ones."""

    findings: tuple[ChannelFinding, ...]

    @property
    def ok(self) -> bool:
        """Every output drives its own actuator, the configured way round."""
        return all(f.ok for f in self.findings)

    @property
    def channel_map(self) -> tuple[int | None, ...]:
        """Per output (axis 1…C), the axis whose sensor it moves."""
        return tuple(f.sensor for f in self.findings)

    @property
    def map_ok(self) -> bool:
        """Whether every output moves its own sensor."""
        return all(f.sensor == f.axis for f in self.findings)

    def corrected_duty_sign(self) -> tuple[int, ...] | None:
        """``control.duty_sign`` as found, if the map is right (else None: rewire first)."""
        if not self.map_ok or any(f.sign is None for f in self.findings):
            return None
        return tuple(f.sign or 1 for f in self.findings)

    def problems(self) -> list[str]:
        """One sentence per mismatch, naming the axes, where they are wired, what to do."""
        out: list[str] = []
        seen: set[int] = set()
        by_axis = {f.axis: f for f in self.findings}

        def wired(*axes: int) -> str:
            known = [str(o) for a in axes if (o := by_axis[a].output) is not None]
            return f" [{'; '.join(known)}]" if known else ""

        for f in self.findings:
            if f.sensor is None:
                out.append(
                    f"axis {f.axis}: no sensor moved ({f.note or 'motor not driven?'})"
                    + wired(f.axis)
                )
            elif f.sensor != f.axis and f.axis not in seen:
                other = by_axis.get(f.sensor)
                if other is not None and other.sensor == f.axis:
                    seen.update((f.axis, f.sensor))
                    out.append(
                        f"axes {f.axis} and {f.sensor} are swapped: output {f.axis} moves "
                        f"sensor {f.sensor} and output {f.sensor} moves sensor {f.axis} "
                        "(swap their motor or sensor wires back)" + wired(f.axis, f.sensor)
                    )
                else:
                    where = wired(f.axis, f.sensor) if f.sensor in by_axis else wired(f.axis)
                    out.append(f"axis {f.axis}: output {f.axis} moves sensor {f.sensor}{where}")
            if f.sensor is not None and f.sign is not None and f.sign != f.configured_sign:
                way = "lowers" if f.sign < 0 else "raises"
                out.append(
                    f"axis {f.axis}: a positive duty {way} the position, but control.duty_sign "
                    f"is {f.configured_sign:+d} (reversed motor: swap its motor leads, or set "
                    f"duty_sign {f.sign:+d})" + wired(f.axis)
                )
            if f.note and f.sensor is not None:
                out.append(f"axis {f.axis}: {f.note}" + wired(f.axis))
        return out


def _finite_or_zero(values: Sequence[Any]) -> list[float]:
    return [float(v) if isinstance(v, int | float) and math.isfinite(v) else 0.0 for v in values]


def analyse_pulses(
    forth_mm: Sequence[Sequence[Any]],
    back_mm: Sequence[Sequence[Any]],
    configured_signs: Sequence[int],
    *,
    min_travel_mm: float = MIN_TRAVEL_MM,
    outputs: Sequence[Output] | None = None,
) -> WiringReport:
    """Find the map and signs from each output's positive (forth) and negative (back) pulse.

    ``forth_mm[i]``/``back_mm[i]`` are every sensor's position change (mm) when the output
    of axis ``i`` was pulsed with a positive, then a negative duty; ``outputs[i]`` is where
    that output is wired (named in the report).
    """
    findings = []
    n = len(forth_mm)
    for i in range(n):
        forth = _finite_or_zero(forth_mm[i])
        back = _finite_or_zero(back_mm[i])
        size = [abs(v) for v in forth]
        main = max(range(n), key=lambda k: size[k])
        travel = forth[main]
        note = ""
        sensor: int | None = main + 1
        sign: int | None = 1 if travel > 0 else -1
        if size[main] < min_travel_mm:
            sensor, sign = None, None
            note = f"largest movement {size[main]:.3f} mm < {min_travel_mm:g} mm"
        else:
            others = sorted(size[k] for k in range(n) if k != main)
            if others[-1] > max(CROSSTALK * size[main], min_travel_mm):
                note = f"another sensor moved {others[-1]:.3f} mm as well (coupled?)"
            if back[main] * travel > 0 or abs(back[main]) < min_travel_mm:
                note = (
                    f"the negative pulse moved it {back[main]:+.3f} mm, not back "
                    f"(the positive one {travel:+.3f} mm): at an end stop or slipping?"
                )
        findings.append(
            ChannelFinding(
                axis=i + 1,
                sensor=sensor,
                sign=sign,
                travel_mm=None if sensor is None else travel,
                configured_sign=int(configured_signs[i]),
                note=note,
                output=None if outputs is None else outputs[i],
            )
        )
    return WiringReport(tuple(findings))


def format_report(report: WiringReport) -> str:
    """The map and signs found against the configured ones, as a table."""
    width = max([5, *(len(f.output.cable) for f in report.findings if f.output)])
    lines = [
        f"output  {'cable':<{width}}  board  channel  moves sensor  travel_mm  sign found  "
        "sign configured  verdict"
    ]
    for f in report.findings:
        travel = "—" if f.travel_mm is None else f"{f.travel_mm:+.3f}"
        sensor = "—" if f.sensor is None else str(f.sensor)
        sign = "—" if f.sign is None else f"{f.sign:+d}"
        o = f.output
        cable, board, channel = (
            ("—", "—", "—") if o is None else (o.cable, str(o.board), str(o.channel))
        )
        lines.append(
            f"{f.axis:>6}  {cable:<{width}}  {board:>5}  {channel:>7}  {sensor:>12}  "
            f"{travel:>9}  {sign:>10}  {f.configured_sign:>+15d}  {'ok' if f.ok else 'MISMATCH'}"
        )
    return "\n".join(lines)


async def check_wiring(
    client: CablectlClient,
    duty_permille: int = 300,
    duration_s: float = 0.5,
    *,
    return_to_start: bool = True,
) -> WiringReport:
    """Pulse every output forth and back and analyse what moved.

    The pulses are open loop and the way back is not exactly the way forth (a pulling
    actuator is slower): with ``return_to_start`` and a wiring that matches the
    configuration, a closed-loop move then puts every cable back at its starting length.
    On a mismatch nothing is driven closed loop.
    """
    start = await client.get_status()
    config = await client.get_config()
    n = len(start.get("axes") or []) or AXES
    signs = config.get("control", {}).get("duty_sign") or [1] * n
    outputs = outputs_of(await client.rpc.call("get_robot"))
    if len(outputs) != n:
        raise CablectlError(
            f"the daemon's robot has {len(outputs)} cables but its status {n} axes; "
            "wiring not checked"
        )
    forth: list[list[Any]] = []
    back: list[list[Any]] = []
    for axis, output in enumerate(outputs):
        for duty, into in ((duty_permille, forth), (-duty_permille, back)):
            result = await client.pulse_axis(output.channel, duty, duration_s, board=output.board)
            if result.get("ended") != "completed":
                raise CablectlError(
                    f"pulse of axis {axis + 1} ({output}) ended early "
                    f"({result.get('ended')}); wiring not checked"
                )
            into.append(list(result.get("delta_mm") or [None] * n))
    report = analyse_pulses(forth, back, signs, outputs=outputs)
    if report.ok and return_to_start:
        await _return_to(client, start)
    return report


async def _return_to(client: CablectlClient, start: dict[str, Any]) -> None:
    """Move back to the lengths of ``start`` (targets, else measured), or the nearest valid.

    Measured lengths off by the sensors' error may be no valid shape; the daemon's refusal
    then names the nearest valid lengths, which are used instead. A refusal without them is
    reported and leaves the robot where the pulses left it.
    """
    lengths: list[float] = []
    for a in start.get("axes") or []:
        value = a.get("target_mm") if a.get("target_mm") is not None else a.get("measured_mm")
        if isinstance(value, int | float):
            lengths.append(float(value))
    if not lengths or len(lengths) != len(start.get("axes") or []):
        return
    try:
        await client.set_cable_lengths(lengths)
    except ApiError as exc:
        data = exc.data if isinstance(exc.data, dict) else {}
        nearest = data.get("nearest_lengths_mm")
        if not isinstance(nearest, list):
            print(f"cablectl: not moved back to the start: {exc}", file=sys.stderr)
            return
        await client.set_cable_lengths(nearest)
    done = await client.wait_until_arrived(60.0)
    if not done.get("arrived"):
        status = done.get("status") or {}
        fault = status.get("fault")
        why = f"{fault['cause']} fault" if isinstance(fault, dict) else "it did not arrive"
        print(f"cablectl: not moved back to the start: {why}", file=sys.stderr)


def corrected_config(config: dict[str, Any], report: WiringReport) -> DaemonConfig | None:
    """The configuration with ``control.duty_sign`` as found (None if the map is wrong)."""
    signs = report.corrected_duty_sign()
    if signs is None:
        return None
    current = DaemonConfig.model_validate(config)
    control = current.control.model_copy(update={"duty_sign": signs})
    return current.model_copy(update={"control": control})


def _check_wiring(args: argparse.Namespace) -> int:
    if not 0 < args.duty_permille <= 1000:
        raise UsageError(f"--duty-permille must be 1…1000, got {args.duty_permille}")
    found: list[tuple[WiringReport, dict[str, Any]]] = []

    async def body(client: CablectlClient) -> int:
        report = await check_wiring(client, args.duty_permille, args.duration_s)
        found.append((report, await client.get_config()))
        return 0

    run_client(args, body)
    report, config = found[0]
    print(format_report(report))
    if args.write_config:
        fixed = corrected_config(config, report)
        if fixed is None:
            print(
                "cablectl: not writing a configuration: swapped or dead channels have no "
                "configuration fix; rewire them and run check-wiring again",
                file=sys.stderr,
            )
        else:
            Path(args.write_config).write_text(fixed.to_toml(), encoding="utf-8")
            signs = list(fixed.control.duty_sign)
            print(f"wrote {args.write_config} (control.duty_sign = {signs})")
    if report.ok:
        print("wiring: every output drives its own actuator, the configured way round")
        return 0
    for problem in report.problems():
        print(f"cablectl: {problem}", file=sys.stderr)
    print(
        "cablectl: wiring does not match the configuration; do not drive the robot "
        "(no move, jog or demo) until it does: a position loop on a swapped or reversed "
        "channel runs away",
        file=sys.stderr,
    )
    return 1
