"""Relay-feedback auto-tuning of one axis (Åström–Hägglund) and step-response figures.

Pure: :class:`RelayExperiment` is stepped with the board time and the measured position
and answers a duty; nothing here reads a clock or does I/O. The same analysis runs on a
trace recorded elsewhere (:func:`analyse_relay_trace`, for the daemon's ``tune_axis``).

Relay experiment: the duty is ``+d`` while the position is below ``setpoint − h`` and
``−d`` above ``setpoint + h`` (hysteresis ``h`` keeps noise from chattering the relay).
The axis settles into a limit cycle of period ``Tu`` and amplitude ``a``; the
describing function of the relay gives the ultimate gain
``Ku = 4 d / (π √(a² − h²))`` (‰ per mm). The first ``discard`` periods (the approach)
are not used.

Rules (:data:`RULES`): ``ziegler_nichols`` (``Kp = 0.6 Ku, Ti = Tu/2, Td = Tu/8``), aggressive;
``tyreus_luyben`` (``Kp = Ku/2.2, Ti = 2.2 Tu, Td = Tu/6.3``), the one proposed: the
position loop contains an integrator (speed → position) and a deadband, for which the
Ziegler–Nichols quarter-decay rule gives large overshoot and poor phase margin, while
Tyreus–Luyben trades some speed for about twice the gain margin; ``no_overshoot``
(``Kp = 0.2 Ku, Ti = Tu/2, Td = Tu/3``). Gains come as ``PidGains`` fields (``ki =
Kp/Ti``, ``kd = Kp·Td``); the other PID fields keep their values.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from cablectl.control.pid import PidGains
from cablectl.errors import UsageError

__all__ = [
    "RULES",
    "RelayExperiment",
    "RelayResult",
    "StepFigures",
    "Trace",
    "TuneAxisParams",
    "TuningRule",
    "analyse_relay_trace",
    "plot_step_responses",
    "simulate_relay",
    "simulate_step",
    "step_figures",
]

TuningRule = Literal["ziegler_nichols", "tyreus_luyben", "no_overshoot"]
RULES: dict[TuningRule, tuple[float, float, float]] = {
    # (Kp / Ku, Ti / Tu, Td / Tu)
    "ziegler_nichols": (0.6, 0.5, 0.125),
    "tyreus_luyben": (1.0 / 2.2, 2.2, 1.0 / 6.3),
    "no_overshoot": (0.2, 0.5, 1.0 / 3.0),
}


class TuneAxisParams(BaseModel):
    """``tune_axis`` params (the daemon method ``cablectl tune`` calls; strict)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)
    axis: int = Field(ge=0, le=15, description="Output channel of ``board`` (0-5 on an Uno).")
    relay_duty_permille: float = Field(
        default=400.0, gt=0.0, le=1000.0, allow_inf_nan=False, description="Relay amplitude, ‰."
    )
    hysteresis_mm: float = Field(
        default=0.1, ge=0.0, le=5.0, allow_inf_nan=False, description="Relay hysteresis, mm."
    )
    cycles: int = Field(default=6, ge=1, le=50, description="Limit-cycle periods to record.")
    board: int = Field(default=0, ge=0, le=15, description="Which board (0: the first).")

    def experiment(self, setpoint_mm: float) -> RelayExperiment:
        """The relay around the axis's present position ``setpoint_mm``."""
        return RelayExperiment(
            setpoint_mm=setpoint_mm,
            relay_duty_permille=self.relay_duty_permille,
            hysteresis_mm=self.hysteresis_mm,
            cycles=self.cycles,
        )


@dataclass(frozen=True, slots=True)
class RelayResult:
    """What a relay experiment found."""

    relay_duty_permille: float
    hysteresis_mm: float
    amplitude_mm: float
    """Half the peak-to-peak position swing of the limit cycle."""
    period_s: float
    """The limit cycle's period ``Tu``."""
    cycles: int
    """Periods averaged."""

    @property
    def ultimate_gain(self) -> float:
        """``Ku`` in ‰ per mm (describing function of a relay with hysteresis)."""
        a, h = self.amplitude_mm, self.hysteresis_mm
        return 4.0 * self.relay_duty_permille / (math.pi * math.sqrt(a * a - h * h))

    def gains(self, rule: TuningRule = "tyreus_luyben", base: PidGains | None = None) -> PidGains:
        """Proposed gains by ``rule`` (kp, ki, kd replaced in ``base``)."""
        kp_r, ti_r, td_r = RULES[rule]
        kp = kp_r * self.ultimate_gain
        ti = ti_r * self.period_s
        td = td_r * self.period_s
        return (base or PidGains()).model_copy(update={"kp": kp, "ki": kp / ti, "kd": kp * td})

    def as_dict(self) -> dict[str, object]:
        """JSON-ready summary with the gains of every rule."""
        return {
            "relay_duty_permille": self.relay_duty_permille,
            "hysteresis_mm": self.hysteresis_mm,
            "amplitude_mm": self.amplitude_mm,
            "period_s": self.period_s,
            "cycles": self.cycles,
            "ultimate_gain_permille_per_mm": self.ultimate_gain,
            "gains": {
                rule: {k: getattr(self.gains(rule), k) for k in ("kp", "ki", "kd")}
                for rule in RULES
            },
        }


@dataclass(slots=True)
class RelayExperiment:
    """A relay with hysteresis around ``setpoint_mm``; :meth:`step` once per sample."""

    setpoint_mm: float
    relay_duty_permille: float = 400.0
    hysteresis_mm: float = 0.05
    cycles: int = 6
    discard: int = 2
    max_duration_s: float = 30.0
    _sign: int = 0
    _switches: list[float] = field(default_factory=list)
    _extremes: list[float] = field(default_factory=list)
    _peak: float = math.nan
    _start: float = math.nan
    times_s: list[float] = field(default_factory=list)
    positions_mm: list[float] = field(default_factory=list)
    duties: list[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not 0.0 < self.relay_duty_permille <= 1000.0:
            raise UsageError("relay_duty_permille must be in (0, 1000]")
        if self.hysteresis_mm < 0.0 or self.cycles < 1 or self.discard < 0:
            raise UsageError("need hysteresis_mm >= 0, cycles >= 1, discard >= 0")

    @property
    def done(self) -> bool:
        """Enough periods recorded (or the time limit passed)."""
        return len(self._switches) >= 2 * (self.cycles + self.discard) + 1 or (
            bool(self.times_s) and self.times_s[-1] - self._start > self.max_duration_s
        )

    def step(self, now: float, position_mm: float) -> int:
        """Record a sample; return the duty (‰) to apply until the next one (0 when done)."""
        if math.isnan(self._start):
            self._start = now
        self.times_s.append(now)
        self.positions_mm.append(position_mm)
        if self.done:
            self.duties.append(0)
            return 0
        e = self.setpoint_mm - position_mm
        sign = self._sign
        if e > self.hysteresis_mm and sign <= 0:
            sign = 1
        elif e < -self.hysteresis_mm and sign >= 0:
            sign = -1
        elif sign == 0:
            sign = 1 if e >= 0.0 else -1  # starting at the setpoint: kick it off
        if sign != self._sign:
            if self._sign != 0:
                self._switches.append(now)
                self._extremes.append(self._peak)
            self._peak = position_mm
            self._sign = sign
        elif sign > 0:  # driving up after a low: track the low until it turns
            self._peak = min(self._peak, position_mm)
        elif sign < 0:
            self._peak = max(self._peak, position_mm)
        duty = round(sign * self.relay_duty_permille)
        self.duties.append(duty)
        return duty

    def trace(self) -> dict[str, object]:
        """The recorded run as the ``tune_axis`` reply (time_s, position_mm, duty, setpoint_mm)."""
        return {
            "time_s": list(self.times_s),
            "position_mm": list(self.positions_mm),
            "duty": list(self.duties),
            "setpoint_mm": self.setpoint_mm,
        }

    def result(self) -> RelayResult:
        """The limit cycle's amplitude and period; :class:`UsageError` if there was none."""
        need = 2 * (self.cycles + self.discard) + 1
        if len(self._switches) < need:
            raise UsageError(
                f"no steady relay oscillation: {len(self._switches)} switches, {need} needed"
                " (raise relay_duty_permille above the deadband, or lower hysteresis_mm)"
            )
        sw = self._switches[2 * self.discard : need]
        ex = self._extremes[2 * self.discard + 1 : need]
        period = (sw[-1] - sw[0]) / self.cycles
        highs = ex[0::2] if len(ex) > 1 else ex
        lows = ex[1::2] if len(ex) > 1 else ex
        amplitude = 0.5 * (float(np.mean(highs)) - float(np.mean(lows)))
        amplitude = abs(amplitude)
        if amplitude <= self.hysteresis_mm:
            raise UsageError(
                f"the oscillation ({amplitude:.3f} mm) is within the hysteresis"
                f" ({self.hysteresis_mm:g} mm): lower hysteresis_mm"
            )
        return RelayResult(
            relay_duty_permille=self.relay_duty_permille,
            hysteresis_mm=self.hysteresis_mm,
            amplitude_mm=amplitude,
            period_s=period,
            cycles=self.cycles,
        )


def analyse_relay_trace(
    times_s: Sequence[float] | npt.ArrayLike,
    positions_mm: Sequence[float] | npt.ArrayLike,
    *,
    setpoint_mm: float,
    relay_duty_permille: float,
    hysteresis_mm: float,
    cycles: int,
) -> RelayResult:
    """Re-run the relay logic over a recorded trace (e.g. the daemon's ``tune_axis`` reply)."""
    exp = RelayExperiment(
        setpoint_mm=setpoint_mm,
        relay_duty_permille=relay_duty_permille,
        hysteresis_mm=hysteresis_mm,
        cycles=cycles,
        max_duration_s=math.inf,
    )
    t_arr = np.asarray(times_s, dtype=np.float64)
    p_arr = np.asarray(positions_mm, dtype=np.float64)
    if t_arr.shape != p_arr.shape or t_arr.ndim != 1:
        raise UsageError("a relay trace needs as many times as positions")
    for t, p in zip(t_arr.tolist(), p_arr.tolist(), strict=True):
        exp.step(t, p)
    return exp.result()


@dataclass(frozen=True, slots=True)
class StepFigures:
    """Figures of a step response (positions in mm, times from the step in s)."""

    step_mm: float
    rise_time_s: float
    """10 % → 90 % of the step."""
    overshoot_mm: float
    overshoot_percent: float
    settling_time_s: float
    """Until the response stays within ``band_mm`` of the final value for good."""
    band_mm: float
    final_error_mm: float


def step_figures(
    times_s: npt.ArrayLike,
    positions_mm: npt.ArrayLike,
    start_mm: float,
    goal_mm: float,
    *,
    band_mm: float = 0.1,
) -> StepFigures:
    """Rise time, overshoot, settling of a recorded step from ``start_mm`` to ``goal_mm``."""
    t = np.asarray(times_s, dtype=np.float64)
    x = np.asarray(positions_mm, dtype=np.float64)
    step = goal_mm - start_mm
    if step == 0.0 or t.size < 2:
        raise UsageError("a step response needs a non-zero step and at least two samples")
    frac = (x - start_mm) / step
    t10 = t[np.argmax(frac >= 0.1)] if np.any(frac >= 0.1) else math.inf
    t90 = t[np.argmax(frac >= 0.9)] if np.any(frac >= 0.9) else math.inf
    over = max(float(((x - goal_mm) * math.copysign(1.0, step)).max()), 0.0)
    outside = np.nonzero(np.abs(x - goal_mm) > band_mm)[0]
    if outside.size == 0:
        settle = 0.0
    elif outside[-1] + 1 < t.size:
        settle = float(t[outside[-1] + 1] - t[0])
    else:
        settle = math.inf
    return StepFigures(
        step_mm=step,
        rise_time_s=float(t90 - t10),
        overshoot_mm=over,
        overshoot_percent=100.0 * over / abs(step),
        settling_time_s=settle,
        band_mm=band_mm,
        final_error_mm=float(abs(x[-1] - goal_mm)),
    )


@dataclass(frozen=True, slots=True)
class Trace:
    """A recorded single-axis run: board time (s), true and measured position (mm), duty (‰)."""

    time_s: npt.NDArray[np.float64]
    true_mm: npt.NDArray[np.float64]
    measured_mm: npt.NDArray[np.float64]
    duty: npt.NDArray[np.float64]

    def as_dict(self) -> dict[str, list[float]]:
        """JSON-ready (the shape of the daemon's ``tune_axis`` reply, plus ``true_mm``)."""
        return {
            "time_s": self.time_s.tolist(),
            "position_mm": self.measured_mm.tolist(),
            "duty": self.duty.tolist(),
            "true_mm": self.true_mm.tolist(),
        }


def _run_axis(
    axis: int,
    start_mm: float,
    controller: RelayExperiment | tuple[PidGains, float],
    duration_s: float,
    *,
    seed: int,
    rate_hz: float = 200.0,
    latency_s: float = 0.002,
) -> Trace:
    """Drive one axis of the control core's plant model with a relay or a PID step."""
    from cablectl.control.pid import PidController
    from cablectl.motion.simulate import ControlPlant

    axes = max(6, axis + 1)  # the plant model's axes are alike: as many as the index needs
    plant = ControlPlant(start_mm=[75.0] * axes, seed=seed)
    positions = [75.0] * axes
    positions[axis] = start_mm
    plant.bank.positions_mm = positions
    pid = None
    if not isinstance(controller, RelayExperiment):
        gains, goal = controller
        pid = PidController(gains)
    period = 1.0 / rate_hz
    steps = round(duration_s * rate_hz)
    out = np.empty((steps, 4))
    duties = [0] * axes
    for k in range(steps):
        now = k * period
        measured = plant.read_mm()[axis]
        true = plant.true_mm()[axis]
        if pid is None:
            assert isinstance(controller, RelayExperiment)
            duty = controller.step(now, measured)
            if controller.done:
                out = out[:k]
                break
        else:
            duty = round(max(-1000.0, min(1000.0, pid.step(goal, measured, now))))
        plant.advance(latency_s)
        duties[axis] = duty
        plant.apply(duties)
        plant.advance(period - latency_s)
        out[k] = (now, true, measured, duty)
    return Trace(out[:, 0], out[:, 1], out[:, 2], out[:, 3])


def simulate_relay(
    axis: int = 0,
    *,
    relay_duty_permille: float = 400.0,
    hysteresis_mm: float = 0.05,
    cycles: int = 6,
    setpoint_mm: float = 75.0,
    seed: int = 0,
) -> tuple[RelayResult, Trace]:
    """Run the relay experiment on the control core's plant model (``--simulate``)."""
    exp = RelayExperiment(
        setpoint_mm=setpoint_mm,
        relay_duty_permille=relay_duty_permille,
        hysteresis_mm=hysteresis_mm,
        cycles=cycles,
    )
    trace = _run_axis(axis, setpoint_mm - 0.5, exp, exp.max_duration_s + 1.0, seed=seed)
    return exp.result(), trace


def simulate_step(
    gains: PidGains, *, axis: int = 0, step_mm: float = 2.0, duration_s: float = 2.0, seed: int = 0
) -> tuple[StepFigures, Trace]:
    """A position step of the bare PID (no feed-forward) on the plant model."""
    start = 75.0
    trace = _run_axis(axis, start, (gains, start + step_mm), duration_s, seed=seed)
    return step_figures(trace.time_s, trace.true_mm, start, start + step_mm), trace


def plot_step_responses(
    path: str,
    responses: Sequence[tuple[str, Trace, StepFigures]],
    relay: Trace | None = None,
) -> None:
    """Write a PNG: the step responses (and the relay trace) with their figures."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = 2 if relay is not None else 1
    fig, axes = plt.subplots(rows, 1, figsize=(8, 3.2 * rows), squeeze=False)
    ax = axes[0][0]
    for label, trace, fig_ in responses:
        ax.plot(
            trace.time_s,
            trace.true_mm - trace.true_mm[0],
            lw=1.0,
            label=(
                f"{label}: rise {fig_.rise_time_s * 1e3:.0f} ms, overshoot"
                f" {fig_.overshoot_mm:.3f} mm, settle {fig_.settling_time_s * 1e3:.0f} ms"
            ),
        )
    if responses:
        step = responses[0][2].step_mm
        band = responses[0][2].band_mm
        ax.axhspan(step - band, step + band, color="0.9")
    ax.set_xlabel("s after the step")
    ax.set_ylabel("position − start, mm")
    ax.legend(fontsize=7)
    ax.set_title("step response of the position PID (true position)")
    if relay is not None:
        ax2 = axes[1][0]
        ax2.plot(relay.time_s, relay.measured_mm, lw=0.8, label="position (measured)")
        ax3 = ax2.twinx()
        ax3.plot(relay.time_s, relay.duty, lw=0.6, color="C3", label="duty ‰")
        ax2.set_xlabel("s")
        ax2.set_ylabel("mm")
        ax3.set_ylabel("duty ‰")
        ax2.set_title("relay experiment")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
