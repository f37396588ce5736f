"""``calibrate model --robot-file``: fit a robot file to a motion-capture recording (no daemon).

Reads the robot description and the ``csv:`` recordings (the fitted one and the held-out
one), fits :mod:`cablectl.calibration.mocap`, writes the fitted description to ``OUT``
(TOML, atomically) and the errors as JSON beside it (``OUT`` with ``.json``).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from cablectl.calibration.files import atomic_write_text
from cablectl.calibration.mocap import (
    DEFAULT_MODEL,
    MocapFit,
    fit_recording,
    read_recording,
    select_samples,
)
from cablectl.errors import ConfigError, UsageError
from cablectl.robot.description import RobotDescription

RUNTIME_NOTE = (
    "the fitted TOML holds everything the forward model needs ([mechanics]: the model, base "
    "pose, marker offset, per-cable gain, play, release gain and slack, per-segment terms, the "
    "residual's weights and memory widths; the geometry in the segments and routes): "
    "cablectl.calibration.mocap.predict_with_description(RobotDescription.from_toml(OUT), "
    "recording) reproduces the errors reported here; 'parameters' lists the same blocks"
)
"""What the report says about using the fit at run time."""

__all__ = ["RUNTIME_NOTE", "MocapRun", "mocap_to_file", "parse_csv_reference", "report_path"]


@dataclass(frozen=True, slots=True)
class MocapRun:
    """What :func:`mocap_to_file` wrote."""

    fit: MocapFit
    out: Path
    report: Path


def parse_csv_reference(text: str, what: str) -> Path:
    """``csv:FILE`` -> the path; anything else is a :class:`UsageError`."""
    if not text.startswith("csv:") or len(text) <= 4:
        raise UsageError(f"{what} must be csv:FILE with --robot-file, got {text!r}")
    return Path(text[4:])


def report_path(out: str | Path) -> Path:
    """The JSON report beside the fitted robot file."""
    return Path(out).with_suffix(".json")


def mocap_to_file(
    robot_file: str | Path,
    reference: str,
    out: str | Path,
    *,
    validate: str | None = None,
    model: str = DEFAULT_MODEL,
    max_evaluations: int = 100,
    exclude_labels: tuple[str, ...] = (),
    progress: Callable[[int, float], None] | None = None,
) -> MocapRun:
    """Fit ``model`` to the ``reference`` recording; write the fitted robot and the report.

    ``exclude_labels``: the reference's samples whose ``pattern_label`` contains one of these
    are left out of the fit (e.g. ``tendon``: the FTDCR v4 single-tendon pulls, a pretensioned
    regime outside the operating range); the held-out recording is scored whole.
    """
    description = RobotDescription.from_toml(robot_file)
    recorded = read_recording(parse_csv_reference(reference, "--reference"), description)
    train = select_samples(recorded, exclude_labels=exclude_labels)
    held = None
    if validate is not None:
        held = read_recording(parse_csv_reference(validate, "--validate"), description)
    fit = fit_recording(
        description,
        train,
        validation=held,
        model=model,
        max_evaluations=max_evaluations,
        progress=progress,
    )
    out_path = Path(out)
    if out_path.suffix == ".json":
        raise ConfigError("--out is the fitted robot TOML; the JSON report is written beside it")
    atomic_write_text(out_path, fit.description.to_toml_str())
    report = fit.report() | {
        "robot_file": str(robot_file),
        "reference": reference,
        "validate": validate,
        "out": str(out_path),
        "excluded_labels": list(exclude_labels),
        "excluded_samples": recorded.tips_m.shape[0] - train.tips_m.shape[0],
        "runtime_use": RUNTIME_NOTE,
    }
    rpath = report_path(out_path)
    atomic_write_text(rpath, json.dumps(report, indent=2) + "\n")
    return MocapRun(fit, out_path, rpath)
