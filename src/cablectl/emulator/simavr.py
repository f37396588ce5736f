"""Firmware in the loop: the compiled sketch (an AVR ELF) runs in simavr behind the emulator.

:class:`SimavrBoard` is a :class:`~cablectl.emulator.board.BoardModel` whose sketch is the real
firmware instead of the Python model of it: the bootloader delay, the link faults, the
actuators, the SoftPots and the robot are the board model's, unchanged, so the pty,
``--link``, ``--control``, ``get_truth``, faults and re-plug work as with the model board.

The ELF runs in ``firmware/sim/simrun.c``, compiled on first use with the C compiler against
libsimavr into a shared library (cached by the hash of its source) and called in-process
through ctypes with the same command lines its stand-alone build reads on stdin (no process
switch per step; one simulated board per process at a time). Lockstep:
the board model advances the simulated MCU in steps of at most :data:`STEP_US` of board time;
before each step the six ADC inputs are set from the SoftPots at the present actuator
positions (each conversion in simavr adds the sensor noise), after it the PWM and direction
pins' duties drive the actuators. The sketch's own clock is simavr's cycle count: no wall
time is involved anywhere, so a run is deterministic for a seed (the FAST clock, the tests).

Real time (a runner whose clock is the wall clock calls :meth:`SimavrBoard.run_free`): no
lockstep; simrun's own thread runs the MCU paced against CLOCK_MONOTONIC, sleeping when ahead,
and Python exchanges with it only when the board sent bytes, a pin changed or it reset (an
eventfd wakes the runner), and at least every :data:`RT_NOTIFY_US` of board time: it takes
the bytes, drives the plant through the pin changes at their board times, and gives the ADC
inputs with their rates of change at the actuators' present speeds (each conversion
extrapolates to its own time). Python's scheduling then no longer holds the board back; a
board more than ``catchup_s`` behind the wall clock lets time slip, and the runner's meter
reports where simavr actually is.

Clock error: a board's ``clock_start_us`` and ``clock_ppm`` (the robot description's
``[[boards]]`` table, as the model boards take them) act on the sketch's own micros(), the
firmware unchanged: simrun sets the Arduino core's Timer0 overflow count when the sketch
reaches main() (the offset, in steps of :data:`MICROS_PER_OVERFLOW`: the start is rounded down
to one), and in real time paces the MCU at ``1 + clock_ppm·1e-6`` of the wall clock's rate. In
lockstep the board model already runs the MCU ``clock_ppm`` faster or slower than true time.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
import shutil
import subprocess
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from cablectl.emulator.board import BoardModel, ChannelPins, PlantClock
from cablectl.emulator.firmware import BoardState, Firmware
from cablectl.emulator.params import ADC_COUNTS_MAX, EmulatorParams
from cablectl.emulator.plant import Plant
from cablectl.errors import LinkError, UsageError
from cablectl.protocol import (
    DecoderCounters,
    Direction,
    Fault,
    FrameDecoder,
    Identify,
    MotorCommand,
    Nack,
    NackCode,
    ResetCause,
    StateFlag,
    Telemetry,
)

__all__ = [
    "BOOTLOADERS",
    "CYCLES_PER_US",
    "MICROS_PER_OVERFLOW",
    "PACING_PRIORITIES",
    "RT_NOTIFY_US",
    "STEP_US",
    "RealtimeStats",
    "SimavrBoard",
    "SimavrFirmware",
    "SimrunProcess",
    "StepResult",
    "build_simrun",
    "find_simrun_source",
    "simavr_available",
]

CYCLES_PER_US = 16
"""The simulated MCU's clock (16 MHz, the Uno's and the Mega's), cycles per µs."""
STEP_US = 1000
"""Longest lockstep step: the physics sees the pins and the firmware sees the SoftPots at least
this often (≤ 6 µm of actuator travel at full speed)."""
RT_NOTIFY_US = 5000
"""Real-time mode: the longest stretch of board time between two exchanges with Python (the
sensor inputs are refreshed, the pins read); bytes sent, pin changes and resets wake it at once."""
BOOTLOADERS = ("none", "optiboot44", "optiboot6", "optiboot8", "stk500v2")
SPARE_INPUT_COUNTS = 511.5
"""What a board input with no actuator behind it reads, in ADC counts (mid-scale)."""
MICROS_PER_OVERFLOW = 1024
"""micros() per Timer0 overflow at 16 MHz (prescaler 64, 256 counts): the step of a clock
offset given to the sketch."""
PACING_PRIORITIES = ("none", "nice", "fifo")
"""Priorities of simrun's pacing thread, lowest first (``$CABLECTL_SIMAVR_PRIORITY``)."""

SIMAVR_HEADER = Path("/usr/include/simavr/sim_avr.h")
_SPIN_SYMBOL = "__stop_program"  # avr-libc's endless loop after main(): a parking spot
_LOOP_SYMBOL = "loop"
_MAIN_SYMBOL = "main"


def find_simrun_source() -> Path | None:
    """``firmware/sim/simrun.c`` of the source tree this package runs from, if any."""
    here = Path(__file__).resolve()
    for parent in here.parents:
        candidate = parent / "firmware" / "sim" / "simrun.c"
        if candidate.is_file():
            return candidate
    return None


def simavr_available() -> str | None:
    """None if the simavr runner can be built here, else why not."""
    if find_simrun_source() is None:
        return "firmware/sim/simrun.c not found (run from a source checkout)"
    if shutil.which(os.environ.get("CC", "cc")) is None:
        return "no C compiler (cc) on PATH"
    if not SIMAVR_HEADER.is_file():
        return f"{SIMAVR_HEADER} missing (apt-get install libsimavr-dev)"
    return None


def build_simrun(cache_dir: Path | None = None) -> Path:
    """Compile simrun.c against libsimavr as a shared library (once per source version).

    Returns its path; ``$CABLECTL_SIMRUN_LIB`` names a prebuilt one instead.
    """
    prebuilt = os.environ.get("CABLECTL_SIMRUN_LIB")
    if prebuilt:
        return Path(prebuilt)
    why = simavr_available()
    if why is not None:
        raise UsageError(f"cannot run the firmware in simavr: {why}")
    source = find_simrun_source()
    assert source is not None
    digest = hashlib.sha256(source.read_bytes()).hexdigest()[:16]
    base = cache_dir or Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    out_dir = base / "cablectl"
    lib = out_dir / f"libsimrun-{digest}.so"
    if lib.is_file():
        return lib
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = out_dir / f".libsimrun-{digest}.{os.getpid()}.so"
    cc = os.environ.get("CC", "cc")
    cmd = [cc, "-std=gnu11", "-O2", "-shared", "-fPIC", "-DSIMRUN_LIBRARY"]
    cmd += ["-I/usr/include/simavr", str(source), "-o", str(tmp), "-lsimavr", "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False, timeout=120)
    if proc.returncode != 0:
        raise UsageError(f"building the simavr runner failed:\n{proc.stderr.strip()}")
    os.replace(tmp, lib)
    return lib


def _elf_symbol(elf: Path, name: str) -> int:
    """Address of ``name`` in ``elf``, read from its ELF symbol table (no binutils needed)."""
    data = elf.read_bytes()
    if data[:4] != b"\x7fELF" or data[4] != 1 or data[5] != 1:
        raise UsageError(f"{elf} is not a 32-bit little-endian ELF (an AVR build of the sketch)")

    def u16(off: int) -> int:
        return int.from_bytes(data[off : off + 2], "little")

    def u32(off: int) -> int:
        return int.from_bytes(data[off : off + 4], "little")

    shoff, shentsize, shnum = u32(32), u16(46), u16(48)
    sections = [shoff + i * shentsize for i in range(shnum)]
    for sh in sections:
        if u32(sh + 4) != 2:  # SHT_SYMTAB
            continue
        sym_off, sym_size, link, entsize = u32(sh + 16), u32(sh + 20), u32(sh + 24), u32(sh + 36)
        str_off = u32(sections[link] + 16)
        for pos in range(sym_off, sym_off + sym_size, entsize):
            name_off = u32(pos)
            end = data.index(b"\0", str_off + name_off)
            if data[str_off + name_off : end].decode("ascii", "replace") == name:
                return u32(pos + 4)
    raise UsageError(f"{elf} has no symbol {name!r}: is it the cablectl sketch?")


@dataclass(frozen=True, slots=True)
class StepResult:
    """What one simulation step produced."""

    t_us: int
    """Simulated time since the process started, µs (across resets)."""
    tx: bytes
    """Bytes the board sent during the step."""
    duty: tuple[int, ...]
    """The signed duty (‰) each channel's PWM and direction pins drive at the end of the step."""
    resets: int
    """MCU resets so far (the watchdog's included)."""
    hanging: bool
    """The main loop is parked (a stall in progress)."""
    changes: tuple[tuple[int, int, int], ...] = ()
    """(t_us, channel, duty) for every change of a channel's pins during the step."""


@dataclass(frozen=True, slots=True)
class RealtimeStats:
    """How the free-running board keeps up with the wall clock (since real time was switched on)."""

    lag_us: int
    """Board time behind the wall clock at the poll, µs (negative: ahead, up to one tick)."""
    peak_lag_us: int
    """The largest lag the pacing thread saw before simulating, µs."""
    slipped_us: int
    """Board time given up because the board fell more than the allowed lag behind, µs."""
    slips: int
    """How many times it did."""
    busy_us: int
    """Wall time the pacing thread spent simulating, µs."""
    wall_us: int
    """Wall time since real time was switched on, µs."""
    nice: int
    """The pacing thread's nice value (-5 where the process may raise priorities, else its own)."""
    window_peak_lag_us: int = 0
    """The largest lag since the previous poll, µs (the pacing thread's, measured before each
    slice it simulates: the board was never further behind)."""
    fifo: int = 0
    """The pacing thread's SCHED_FIFO priority (0: not real-time scheduled)."""
    wake_late_us: int = 0
    """The most the OS ran the pacing thread late after one of its sleeps, µs (the part of
    the lag that is the machine's: a board whose lag is no more than that kept up)."""
    slice_max_us: int = 0
    """The longest wall time one slice took, µs (a slow simulation, or the thread preempted
    while simulating)."""
    yielded_us: int = 0
    """Wall time the thread gave the MCU to other commands (faults, `rt 0`), µs."""


class SimrunProcess:
    """One simulated MCU with the ELF loaded: simrun's command lines (see simrun.c) as methods.

    In-process through ctypes. The library holds one MCU in its globals, so each instance open
    at the same time (the boards of a robot of several) loads its own copy of it.
    """

    _lock = threading.Lock()
    _busy: set[Path] = set()  # noqa: RUF012  (the libraries in use, shared by the class)

    def __init__(self, elf: Path, simrun: Path | None = None, *, seed: int = 0) -> None:
        self.elf = Path(elf)
        if not self.elf.is_file():
            raise UsageError(f"firmware ELF {self.elf} not found (build it: make -C firmware)")
        self._spin = _elf_symbol(self.elf, _SPIN_SYMBOL)
        self._loop = _elf_symbol(self.elf, _LOOP_SYMBOL)
        self._micros_addr = _elf_symbol(self.elf, "timer0_overflow_count") & 0xFFFF
        self._main = _elf_symbol(self.elf, _MAIN_SYMBOL)
        with SimrunProcess._lock:
            self._lib_path = _free_library(Path(simrun or build_simrun()))
            SimrunProcess._busy.add(self._lib_path)
        try:
            lib = ctypes.CDLL(str(self._lib_path))
        except OSError:
            self._release()
            raise
        lib.simrun_open.argtypes = [ctypes.c_char_p]
        lib.simrun_open.restype = ctypes.c_int
        lib.simrun_command.argtypes = [ctypes.c_char_p]
        lib.simrun_command.restype = ctypes.c_char_p
        lib.simrun_close.argtypes = []
        lib.simrun_close.restype = None
        lib.simrun_rt_fd.argtypes = []
        lib.simrun_rt_fd.restype = ctypes.c_int
        lib.simrun_rt_now_us.argtypes = []
        lib.simrun_rt_now_us.restype = ctypes.c_ulonglong
        if lib.simrun_open(str(self.elf).encode()) != 0:
            self._release()
            raise UsageError(f"simavr cannot load {self.elf}")
        self._lib: ctypes.CDLL | None = lib
        self.t_us = 0
        info = json.loads(self._cmd("info")[0])
        self.mcu: str = info["mcu"]
        """The simulated MCU, from the ELF: ``atmega328p`` (the Uno) or ``atmega2560``."""
        self.channels: int = info["channels"]
        """The board's channels (6 on the Uno, 12 on the Mega 2560): every input and duty."""
        self._cmd(f"seed {seed}")
        self._cmd(f"microsaddr {self._micros_addr}")

    def _cmd(self, line: str) -> list[str]:
        lib = self._lib
        if lib is None:
            raise LinkError("the simulated board is closed")
        raw: bytes = lib.simrun_command(line.encode())
        lines = raw.decode().splitlines()
        if not lines or lines[-1] != "ok":
            error = next((ln for ln in lines if ln.startswith("err")), "err no reply")
            raise LinkError(f"simavr runner: {error[4:]} (during {line.split()[0]!r})")
        return lines[:-1]

    def step(
        self, us: int, counts: Sequence[float] | None = None, sigma_counts: float = 0.0
    ) -> StepResult:
        """Simulate ``us`` microseconds (first setting the ADC inputs as :meth:`set_inputs`)."""
        inputs = ""
        if counts is not None:
            inputs = " " + " ".join(f"{c:.4f}" for c in counts) + f" {sigma_counts:.4f}"
        return self._step_result(self._cmd(f"step {max(int(us), 0)}{inputs}"))

    def _step_result(self, lines: list[str]) -> StepResult:
        head = lines[0].split()
        n = self.channels
        if head[0] != "S" or len(head) != 5 + n:
            raise LinkError(f"simavr runner: unexpected step reply {lines[0]!r}")
        self.t_us = int(head[1])
        changes = tuple(
            (int(p[1]), int(p[2]), int(p[3])) for p in (ln.split() for ln in lines[1:]) if p
        )
        return StepResult(
            t_us=self.t_us,
            tx=b"" if head[2] == "-" else bytes.fromhex(head[2]),
            duty=tuple(int(v) for v in head[3 : 3 + n]),
            resets=int(head[3 + n]),
            hanging=head[4 + n] == "1",
            changes=changes,
        )

    def clock_offset(self, start_us: int) -> int:
        """From the next reset on, start the sketch's micros() at ``start_us`` rounded down to
        a Timer0 overflow (:data:`MICROS_PER_OVERFLOW`); return the start it gets, µs."""
        if not 0 <= start_us < 2**32:
            raise UsageError("a clock offset is 0 <= start_us < 2**32")
        overflows = start_us // MICROS_PER_OVERFLOW
        self._cmd(f"clock {self._main} {overflows}")
        return overflows * MICROS_PER_OVERFLOW

    def realtime(
        self,
        on: bool,
        *,
        max_lag_us: int = 20000,
        notify_us: int = RT_NOTIFY_US,
        priority: str = "nice",
        clock_ppm: float = 0.0,
    ) -> None:
        """Let simrun's own thread run the MCU in real time (CLOCK_MONOTONIC), or stop it.

        While on, :meth:`step` and :meth:`run` are refused; read what happened with
        :meth:`poll`. A board more than ``max_lag_us`` behind the wall clock lets time slip.
        ``priority`` of the pacing thread (one of :data:`PACING_PRIORITIES`, each where
        allowed, else the next lower): ``none`` the process's own, ``nice`` nice -5, ``fifo``
        SCHED_FIFO 10. ``clock_ppm``: the board's clock runs that much fast (its MCU at
        ``16 (1 + clock_ppm·1e-6)`` cycles per wall-clock µs).
        """
        if on:
            if priority not in PACING_PRIORITIES:
                raise UsageError(f"priority must be one of {', '.join(PACING_PRIORITIES)}")
            if not abs(clock_ppm) < 1e5:
                raise UsageError("|clock_ppm| must be below 1e5")
            level = PACING_PRIORITIES.index(priority)
            self._cmd(f"rt 1 {int(max_lag_us)} {int(notify_us)} {level} {clock_ppm:.6f}")
        else:
            self._cmd("rt 0")

    def paced_us(self, mono_ns: int) -> float:
        """Real time: where the pacing keeps the board at ``CLOCK_MONOTONIC`` instant
        ``mono_ns`` (µs as :attr:`t_us`; the board is there or, lagging, behind it)."""
        (line,) = self._cmd("rtclock")
        clock = json.loads(line)
        elapsed_ns = mono_ns - int(clock["anchor_ns"])
        cycles = elapsed_ns * CYCLES_PER_US / 1000.0 * float(clock["rate"])
        return (int(clock["anchor_cycle"]) + cycles - int(clock["slipped_cycles"])) / CYCLES_PER_US

    def wake_fd(self) -> int:
        """An eventfd, readable when the real-time board has news for :meth:`poll`."""
        lib = self._lib
        if lib is None:
            raise LinkError("the simulated board is closed")
        fd = int(lib.simrun_rt_fd())
        if fd < 0:
            raise LinkError("simavr runner: no eventfd")
        return fd

    def live_us(self) -> int:
        """Real time: where the board is now (µs, as :attr:`t_us`), without taking its lock."""
        lib = self._lib
        if lib is None:
            raise LinkError("the simulated board is closed")
        return int(lib.simrun_rt_now_us())

    def poll(self) -> tuple[StepResult, RealtimeStats]:
        """What the real-time board did since the last poll (pin changes always listed)."""
        lines = self._cmd("poll")
        if len(lines) < 2 or not lines[-1].startswith("R "):
            raise LinkError(f"simavr runner: unexpected poll reply {lines!r}")
        rt = [int(v) for v in lines[-1].split()[1:]]
        return self._step_result(lines[:-1]), RealtimeStats(*rt)

    def hold_mailbox(self, us: int) -> None:
        """Tests: hold the real-time mailbox for ``us``, as a host thread preempted holding it."""
        self._cmd(f"xhold {int(us)}")

    def set_inputs_moving(
        self, counts: Sequence[float], sigma_counts: float, rates: Sequence[float]
    ) -> None:
        """ADC inputs as :meth:`set_inputs`, from now on changing by ``rates`` counts per µs."""
        values = " ".join(f"{c:.4f}" for c in counts)
        slopes = " ".join(f"{r:.7f}" for r in rates)
        self._cmd(f"inputs {values} {sigma_counts:.4f} {slopes}")

    def run(self, us: int) -> tuple[list[tuple[int, int]], list[tuple[int, int, int]]]:
        """Simulate ``us``; return (time µs, byte) sent and (time µs, channel, duty) pin changes."""
        (line,) = self._cmd(f"run {max(int(us), 0)}")
        result = json.loads(line)
        self.t_us = int(result["t_us"])
        tx = bytes.fromhex(result["tx"])
        sent = list(zip((int(t) for t in result["tx_us"]), tx, strict=True))
        outs = [(int(t), int(ch), int(d)) for t, ch, d in result["outs"]]
        return sent, outs

    def send(self, data: bytes) -> None:
        """Queue bytes for the board's RX pin (they arrive at the UART's byte rate)."""
        if data:
            self._cmd(f"rx {data.hex()}")

    def set_inputs(self, counts: Sequence[float], sigma_counts: float) -> None:
        """ADC inputs in (real) counts; each conversion adds N(0, sigma) and floors."""
        values = " ".join(f"{c:.4f}" for c in counts)
        self._cmd(f"adcc {values} {sigma_counts:.4f}")

    def reset(self, mcusr: int) -> None:
        """Reset the MCU now with these MCUSR flags."""
        self._cmd(f"reset {int(mcusr)}")

    def bootloader(self, mode: str) -> None:
        """What a bootloader does to MCUSR/R2 after each reset (see simrun.c)."""
        if mode not in BOOTLOADERS:
            raise UsageError(f"bootloader must be one of {', '.join(BOOTLOADERS)}")
        self._cmd(f"boot {mode}")

    def hang(self, us: int) -> None:
        """Stall the main loop for ``us`` (between two passes; interrupts keep running)."""
        self._cmd(f"hang {int(us)} {self._spin} {self._loop}")

    def peek(self, address: int, count: int) -> bytes:
        """``count`` bytes of the MCU's data space from ``address`` (registers, then SRAM)."""
        (line,) = self._cmd(f"peek {int(address)} {int(count)}")
        return bytes(json.loads(line)["bytes"])

    def adc_log(self) -> tuple[list[int], list[tuple[float, int]]]:
        """Since the last call: the sketch's micros() at each acquisition start, and (simulated
        µs, input or -1) of every conversion."""
        (line,) = self._cmd("adclog")
        log = json.loads(line)
        return [int(m) for m in log["acq_micros"]], [(c / 16, int(ch)) for c, ch in log["conv"]]

    def rx_log(self) -> list[float]:
        """Since the last call: simulated µs at which the UART receive interrupt was entered."""
        (line,) = self._cmd("rxlog")
        return [float(t) for t in json.loads(line)["rx_us"]]

    def outlog(self, on: bool) -> None:
        """Report every pin change in :meth:`step`."""
        self._cmd(f"outlog {int(on)}")

    def close(self) -> None:
        """Free the simulated MCU (another one may be opened then)."""
        lib, self._lib = self._lib, None
        if lib is not None:
            lib.simrun_close()
            self._release()

    def _release(self) -> None:
        with SimrunProcess._lock:
            SimrunProcess._busy.discard(self._lib_path)


def _free_library(path: Path) -> Path:
    """``path``, or a copy of it beside it that no open instance uses (a copy loads with
    globals of its own: another MCU). Call with the class lock held."""
    k = 0
    while True:
        candidate = path if k == 0 else path.with_name(f"{path.stem}.{k}{path.suffix}")
        if candidate not in SimrunProcess._busy:
            break
        k += 1
    if k and not candidate.exists():
        tmp = candidate.with_name(f".{candidate.name}.{os.getpid()}")
        shutil.copyfile(path, tmp)
        os.replace(tmp, candidate)
    return candidate


class _SensorsView:
    """A board's SoftPots of a shared plant: its channel k is cable ``cables[k]``."""

    def __init__(self, sensors: Any, cables: tuple[int, ...]) -> None:
        self._sensors = sensors
        self._cables = cables

    @property
    def params(self) -> Any:
        """The SoftPot figures."""
        return self._sensors.params

    def wiper_fraction(self, channel: int, position_mm: float) -> float:
        """Cable ``cables[channel]``'s wiper voltage as a fraction of the supply."""
        return float(self._sensors.wiper_fraction(self._cables[channel], position_mm))


class _ActuatorsView:
    """A board's actuators of a shared plant, in its channel order."""

    def __init__(self, actuators: Any, cables: tuple[int, ...]) -> None:
        self._actuators = actuators
        self._cables = cables

    @property
    def positions_mm(self) -> tuple[float, ...]:
        """Its cables' rod positions, mm."""
        rods = self._actuators.positions_mm
        return tuple(rods[c] for c in self._cables)

    @property
    def speeds_mm_s(self) -> tuple[float, ...]:
        """Its cables' drive speeds, mm/s."""
        speeds = self._actuators.speeds_mm_s
        return tuple(speeds[c] for c in self._cables)


class CablesView:
    """One board's part of a robot's plant (several boards), as the sketch in simavr sees a
    plant: channel k is cable ``cables[k]`` (channels 0 … k−1 used, the rest spare inputs);
    its outputs go through the board's :class:`~cablectl.emulator.board.ChannelPins`."""

    def __init__(self, plant: Plant, cables: tuple[int, ...], pins: ChannelPins) -> None:
        self.channels = len(cables)
        self.sensors = _SensorsView(plant.sensors, cables)
        self.actuators = _ActuatorsView(plant.actuators, cables)
        self._pins = pins

    def apply(self, motor_duty: Sequence[int]) -> None:
        """The board's duties onto its cables."""
        self._pins.apply(motor_duty)


class SimavrFirmware(Firmware):
    """One run of the real sketch in simavr, seen through the interface of :class:`Firmware`.

    The board model calls it as it calls the Python firmware; the protocol state it reports
    (state, flags, masks, applied duties) is what the sketch's own frames say.
    """

    def __init__(
        self,
        sim: SimrunProcess,
        plant: Plant | CablesView,
        params: EmulatorParams,
        *,
        reset_cause: int,
        start_us: int = 0,
        realtime: bool = False,
        max_lag_us: int = 20000,
        advance_plant: Callable[[int], None] | None = None,
        priority: str = "nice",
    ) -> None:
        super().__init__(
            plant,  # type: ignore[arg-type]  # only its apply() is used by Firmware's base
            build_id=0,
            reset_cause=reset_cause,
            start_us=start_us,
            channels=sim.channels,
        )
        self.realtime = realtime
        """The sketch runs by itself in real time (simrun's thread), not stepped in lockstep."""
        self._max_lag_us = max_lag_us
        self._advance_plant = advance_plant
        self._duty: list[int] = [0] * sim.channels
        self.board_us = start_us
        """Real time: the board time simavr had reached at the latest poll."""
        self.rt_stats: RealtimeStats | None = None
        """Real time: the pacing thread's figures at the latest poll."""
        self._peak_lag_us = 0  # since take_peak_lag_us()
        self._priority = priority
        self._sim = sim
        self._plant = plant
        self._params = params
        self._origin_us = start_us  # board µs at the sim's reset
        self._sim_origin = sim.t_us
        self._out = bytearray()
        self._observer = FrameDecoder(Direction.BOARD_TO_HOST, sim.channels)
        self._rx_observer = FrameDecoder(Direction.HOST_TO_BOARD, sim.channels)
        self._resets = 0
        self.reboots = 0
        """Resets the sketch went through by itself (the hardware watchdog)."""
        self.pin_changes: list[tuple[int, int, int]] = []
        """(board µs, channel, duty) of every pin change, when :attr:`log_pins` is set."""
        self.log_pins = False

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Reset the MCU (its bootloader has run): the sketch starts from its first instruction."""
        mcusr = self.reset_cause & 0x0F or int(ResetCause.POWER_ON)
        self._sim.reset(mcusr)
        self._resets = self._sim.step(0).resets
        self._sim_origin = self._sim.t_us
        self.state = BoardState.WAIT_HELLO
        if self.realtime:
            self._duty = [0] * self.channels
            self.board_us = self.now_us
            self._send_inputs()
            self._sim.realtime(
                True,
                max_lag_us=self._max_lag_us,
                priority=self._priority,
                clock_ppm=self._params.board.clock_ppm,
            )

    # ------------------------------------------------------------------ time

    def next_event_us(self) -> int:
        """The end of the next lockstep step (real time: none; the board wakes its runner)."""
        return self.now_us + (10 * RT_NOTIFY_US if self.realtime else STEP_US)

    def run_until(self, t_us: int) -> None:
        """Simulate up to board time ``t_us`` in lockstep steps with the plant.

        Real time: take what the free-running board did meanwhile (it is where the wall clock
        is, or behind it: :attr:`board_us`), drive the plant through its pin changes, and give
        it the SoftPots' readings with their present rates of change.
        """
        if self.realtime:
            self._exchange()
            self.now_us = max(self.now_us, t_us)
            return
        while self.now_us < t_us:
            dt = min(t_us - self.now_us, STEP_US)
            result = self._sim.step(dt, *self._inputs())
            self.now_us += dt
            self._plant.apply(result.duty)
            if self.log_pins:
                base = self._origin_us - self._sim_origin
                self.pin_changes.extend((t + base, ch, d) for t, ch, d in result.changes)
            if result.resets != self._resets:
                self._resets = result.resets
                self.reboots += 1
                self.state = BoardState.BOOT
            self._observe(result.tx)

    def live_board_us(self) -> int:
        """Real time: the board time simavr has reached right now."""
        return self._sim.live_us() + self._origin_us - self._sim_origin

    def take_peak_lag_us(self) -> int:
        """Real time: the most the board was behind the wall clock since the last call, µs."""
        peak, self._peak_lag_us = self._peak_lag_us, 0
        return peak

    def paced_board_us(self, mono_ns: int) -> float:
        """Real time: the board's clock (µs) where simrun's pacing keeps it at
        ``CLOCK_MONOTONIC`` instant ``mono_ns``."""
        return self._sim.paced_us(mono_ns) + self._origin_us - self._sim_origin

    def _exchange(self) -> None:
        result, self.rt_stats = self._sim.poll()
        self._peak_lag_us = max(self._peak_lag_us, self.rt_stats.window_peak_lag_us)
        base = self._origin_us - self._sim_origin
        for t, ch, d in result.changes:
            if self._advance_plant is not None:
                self._advance_plant(t + base)
            self._duty[ch] = d
            self._plant.apply(self._duty)
        if self.log_pins:
            self.pin_changes.extend((t + base, ch, d) for t, ch, d in result.changes)
        self.board_us = max(self.board_us, result.t_us + base)
        if self._advance_plant is not None:
            self._advance_plant(self.board_us)
        if list(result.duty) != self._duty:  # a change the log missed (it holds 4096)
            self._duty = list(result.duty)
            self._plant.apply(self._duty)
        if result.resets != self._resets:
            self._resets = result.resets
            self.reboots += 1
            self.state = BoardState.BOOT
        self._observe(result.tx)
        self._send_inputs()

    def _send_inputs(self) -> None:
        """The SoftPots now, and how fast each reading moves at the actuators' present speeds."""
        counts, sigma = self._inputs()
        sensors = self._plant.sensors
        positions = self._plant.actuators.positions_mm
        speeds = self._plant.actuators.speeds_mm_s
        rates = [0.0] * len(counts)
        for ch in range(self._plant.channels):
            ahead = sensors.wiper_fraction(ch, positions[ch] + speeds[ch] * 1e-3)
            rates[ch] = (ahead * ADC_COUNTS_MAX + 0.5 - counts[ch]) / 1000.0
        self._sim.set_inputs_moving(counts, sigma, rates)

    def _inputs(self) -> tuple[list[float], float]:
        """The SoftPots' wiper voltages now, in ADC counts (+0.5: conversions round).

        A board with more channels than the plant has actuators (9 cables on a 12-channel
        Mega) reads mid-scale on the spare inputs, as if each had a fixed divider fitted: a
        floating or grounded input would latch a sensor-rail fault there.
        """
        sensors = self._plant.sensors
        positions = self._plant.actuators.positions_mm
        counts = [
            sensors.wiper_fraction(ch, positions[ch]) * ADC_COUNTS_MAX + 0.5
            for ch in range(self._plant.channels)
        ]
        counts += [SPARE_INPUT_COUNTS] * (self.channels - len(counts))
        return counts, sensors.params.noise_counts

    # ------------------------------------------------------------------ bytes

    def receive(self, data: bytes) -> None:
        """Bytes from the host reach the board's RX pin now."""
        for frame in self._rx_observer.feed(data):
            if isinstance(frame.message, MotorCommand):
                self.motor_log.append(self.now_us)  # when a MOTOR reached the pin
        self._sim.send(data)

    def take_output(self) -> bytes:
        """Return and forget what the board sent."""
        data = bytes(self._out)
        self._out.clear()
        return data

    def note_rx_overflow(self) -> None:
        """Not used: in simavr the sketch's own UART driver sees its overflows."""

    def hang(self, duration_s: float) -> None:
        """Stall the sketch's main loop (interrupts keep running) for ``duration_s``."""
        self._sim.hang(round(duration_s * 1e6))

    @property
    def decoder_counters(self) -> DecoderCounters:
        """The receive counters of the bytes the board got (the protocol's decoder on them)."""
        return self._rx_observer.counters

    def _observe(self, data: bytes) -> None:
        if not data:
            return
        self._out += data
        for frame in self._observer.feed(data):
            msg = frame.message
            self.counters.frames += 1
            if isinstance(msg, Telemetry):
                self.counters.telemetry += 1
                self.applied = tuple(msg.duty)
                self.raw = tuple(msg.raw)
                self.rail_mask = msg.rail_mask
                self.limit_mask = msg.limit_mask
                self.last_motor_seq = msg.last_motor_seq
                flags = StateFlag(msg.state_flags)
                self.estop_latched = bool(flags & StateFlag.ESTOP)
                self.watchdog_tripped = bool(flags & StateFlag.WATCHDOG)
                if flags & StateFlag.ARMED:
                    self.state = BoardState.ARMED
            elif isinstance(msg, Identify):
                self.reset_cause = int(msg.reset_cause)
                if self.state is BoardState.BOOT:
                    self.state = BoardState.WAIT_HELLO
            elif isinstance(msg, Nack):
                self.counters.nacks += 1
                if msg.code == NackCode.VERSION:
                    self.state = BoardState.WAIT_HELLO
            elif isinstance(msg, Fault):
                self.counters.faults += 1


class SimavrBoard(BoardModel):
    """A :class:`BoardModel` whose sketch is the compiled firmware running in simavr."""

    catchup_s = 0.02
    """The longest lag behind the runner's clock while the sketch runs (see ``max_catchup_s``):
    beyond it time slips; up to it the board catches up by running faster than real time."""

    def __init__(
        self,
        elf: str | os.PathLike[str],
        params: EmulatorParams | None = None,
        now: float = 0.0,
        *,
        powered: bool = True,
        simrun: Path | None = None,
        bootloader: str = "none",
        plant: Plant | None = None,
        pins: ChannelPins | None = None,
        plant_clock: PlantClock | None = None,
        cables: Sequence[int] | None = None,
    ) -> None:
        params = params or EmulatorParams()
        self.priority = os.environ.get("CABLECTL_SIMAVR_PRIORITY", "fifo")
        """Real time: the pacing thread's priority (:data:`PACING_PRIORITIES`): by default
        SCHED_FIFO where the process may (root, CAP_SYS_NICE, a user's `rtprio` limit), else
        nice -5 where it may, else its own. The board is hardware with a CPU of its own: it
        must not wait for the host's processes, and paced, it takes a bounded share of a core
        (it sleeps when it has caught up)."""
        if self.priority not in PACING_PRIORITIES:
            raise UsageError(
                f"CABLECTL_SIMAVR_PRIORITY must be one of {', '.join(PACING_PRIORITIES)}"
            )
        self.sim = SimrunProcess(Path(elf), simrun, seed=params.seed)
        self.sim.bootloader(bootloader)
        # the sketch's micros() starts where the model board's clock would, to 1024 µs: the
        # board's bookkeeping (its clock at a true instant, the plant's time) takes that start
        start_us = self.sim.clock_offset(params.board.clock_start_us)
        params = replace(params, board=replace(params.board, clock_start_us=start_us))
        self.realtime = False
        """The sketch runs in real time by itself (:meth:`run_free`), else in lockstep."""
        self._view: CablesView | None = None
        if pins is not None and plant is not None and cables is not None:
            if pins.channels != self.sim.channels:
                self.sim.close()
                raise UsageError(
                    f"the sketch {elf} drives {self.sim.channels} channels; this board of the "
                    f"robot has {pins.channels}"
                )
            self._view = CablesView(plant, tuple(cables), pins)
        super().__init__(
            params, now, powered=powered, plant=plant, pins=pins, plant_clock=plant_clock
        )

    def run_free(self) -> int:
        """From the next sketch start on, let simavr run the sketch in real time by itself.

        For a runner whose clock is the wall clock: simrun's thread paces the MCU against
        CLOCK_MONOTONIC and Python only exchanges bytes, pins and sensor inputs with it when
        something happened or every :data:`RT_NOTIFY_US` of board time. Returns the file
        descriptor that becomes readable then (read it to clear it, then :meth:`advance`).
        """
        self.realtime = True
        return self.sim.wake_fd()

    @property
    def max_catchup_s(self) -> float | None:
        """:attr:`catchup_s` while the sketch runs; None while there is nothing to simulate (no
        power, the bootloader's delay): catching up costs nothing then, and a slip there would
        show a board behind real time that is not."""
        return self.catchup_s if self.firmware is not None else None

    @max_catchup_s.setter
    def max_catchup_s(self, value: float | None) -> None:
        self.catchup_s = 0.0 if value is None else value

    @property
    def now(self) -> float:
        """The latest time the board was advanced to; real time: where simavr is right now
        (which the runner compares with its clock: the board's lag, not the runner's)."""
        fw = self.firmware
        if isinstance(fw, SimavrFirmware) and fw.realtime:
            return max(self._true_time(fw.live_board_us()), self._sketch_start)
        return self._now

    def paced_clock_us(self, mono_ns: int) -> float | None:
        """Real time: this board's clock (µs, unwrapped) where simrun paces it at the host's
        ``CLOCK_MONOTONIC`` instant ``mono_ns`` (``time.monotonic_ns()``); None in lockstep or
        while no sketch runs. The truth the daemon's clock alignment is measured against."""
        fw = self.firmware
        if isinstance(fw, SimavrFirmware) and fw.realtime:
            return fw.paced_board_us(mono_ns)
        return None

    def take_peak_lag_s(self) -> float:
        """Real time: the most the sketch was behind the wall clock since the last call, s."""
        fw = self.firmware
        if isinstance(fw, SimavrFirmware) and fw.realtime:
            return fw.take_peak_lag_us() / 1e6
        return 0.0

    def _pause(self) -> None:
        fw = self.firmware
        if isinstance(fw, SimavrFirmware) and fw.realtime:
            self.sim.realtime(False)

    def _do_reset(self, at: float, cause: ResetCause) -> None:
        self._pause()
        super()._do_reset(at, cause)

    def power_off(self, now: float) -> None:
        """Cut the power: simavr stops running the sketch."""
        self._run_to(now)
        self._pause()
        super().power_off(now)

    def _start_sketch(self, at: float) -> None:
        self._boot_done_at = None
        self._sketch_start = at
        self.boots += 1
        fw = SimavrFirmware(
            self.sim,
            self.plant if self._view is None else self._view,
            self.params,
            reset_cause=self._reset_cause,
            start_us=self.params.board.clock_start_us,
            realtime=self.realtime,
            max_lag_us=round(self.catchup_s * 1e6),
            advance_plant=lambda board_us: self._step_plant(self._true_time(board_us)),
            priority=self.priority,
        )
        self.firmware = fw
        fw.start()
        self._collect()

    def hang(self, duration_s: float, now: float) -> None:
        """Stall the sketch's main loop in simavr: its interrupts run on (RX buffering, PWM,
        the watchdog's interrupt), and a stall reaching the hardware watchdog resets it."""
        if duration_s <= 0:
            raise UsageError("hang duration must be > 0")
        self._run_to(now)
        fw = self.firmware
        if isinstance(fw, SimavrFirmware):
            fw.hang(duration_s)

    def stats(self) -> dict[str, Any]:
        """The board model's counters, plus the sketch's own resets in simavr."""
        stats = super().stats()
        fw = self.firmware
        stats["backend"] = "firmware"
        stats["elf"] = str(self.sim.elf)
        stats["firmware_reboots"] = fw.reboots if isinstance(fw, SimavrFirmware) else 0
        rt = fw.rt_stats if isinstance(fw, SimavrFirmware) else None
        stats["simavr_pacing"] = "realtime" if self.realtime else "lockstep"
        if rt is not None:
            stats["simavr_realtime"] = {
                "lag_ms": rt.lag_us / 1e3,
                "peak_lag_ms": rt.peak_lag_us / 1e3,
                "slipped_s": rt.slipped_us / 1e6,
                "slips": rt.slips,
                "busy": round(rt.busy_us / rt.wall_us, 3) if rt.wall_us else None,
                "thread_nice": rt.nice,
                "thread_fifo": rt.fifo,
                "wake_late_max_ms": rt.wake_late_us / 1e3,
                "slice_max_ms": rt.slice_max_us / 1e3,
                "yielded_ms": rt.yielded_us / 1e3,
            }
        return stats

    def close(self) -> None:
        """Stop the simavr process."""
        self.sim.close()
