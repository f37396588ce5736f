from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from cablectl.control.axes import AxisGeometry, AxisMap, StrokeLimitError
from cablectl.errors import UsageError


def test_default_geometry() -> None:
    amap = AxisMap()
    # At mid-stroke every cable has its rest length: 200 mm (segment 1), 420 mm (segment 2).
    assert amap.positions_to_lengths([75.0] * 6) == (200.0,) * 3 + (420.0,) * 3
    # Extending the actuator by 75 mm (to full stroke) shortens the cable by 75 mm.
    assert amap.positions_to_lengths([150.0] * 6) == (125.0,) * 3 + (345.0,) * 3
    assert amap.lengths_to_positions([200.0, 190.0, 210.0, 420.0, 400.0, 440.0]) == (
        75.0,
        85.0,
        65.0,
        75.0,
        95.0,
        55.0,
    )


def test_reversed_mounting() -> None:
    geo = AxisGeometry(rest_length_mm=200.0, sign=-1)
    assert geo.position_mm(190.0) == 65.0
    assert geo.length_mm(65.0) == 190.0
    assert geo.length_range_mm() == (125.0, 275.0)


@settings(max_examples=100, deadline=None)
@given(
    positions=st.lists(st.floats(0.0, 150.0), min_size=6, max_size=6),
    signs=st.lists(st.sampled_from([1, -1]), min_size=6, max_size=6),
    zero=st.floats(10.0, 140.0),
)
def test_round_trip(positions: list[float], signs: list[int], zero: float) -> None:
    amap = AxisMap(
        axes=tuple(AxisGeometry(rest_length_mm=300.0, zero_mm=zero, sign=s) for s in signs)
    )
    lengths = amap.positions_to_lengths(positions)
    assert amap.lengths_to_positions(lengths) == pytest.approx(positions, abs=1e-9)


def test_out_of_stroke_targets_are_refused() -> None:
    amap = AxisMap()
    lo, hi = amap.axes[4].length_range_mm()
    assert (lo, hi) == (345.0, 495.0)
    with pytest.raises(StrokeLimitError, match="axis 4") as exc:
        amap.lengths_to_positions([200.0] * 3 + [420.0, lo - 0.5, 420.0])
    assert isinstance(exc.value, UsageError)
    assert exc.value.axis == 4
    assert exc.value.position_mm == pytest.approx(150.5)
    # The ends of the stroke themselves are allowed.
    amap.lengths_to_positions([125.0, 275.0, 200.0, lo, hi, 420.0])
    with pytest.raises(StrokeLimitError):
        amap.check_positions([75.0] * 5 + [-0.1])
    with pytest.raises(UsageError):
        amap.lengths_to_positions([200.0] * 5)


def test_narrower_stroke_and_validation() -> None:
    geo = AxisGeometry(rest_length_mm=200.0, stroke_min_mm=5.0, stroke_max_mm=145.0)
    amap = AxisMap(axes=(geo,) * 6)
    with pytest.raises(StrokeLimitError):
        amap.lengths_to_positions([200.0] * 5 + [126.0])  # position 149 > 145
    with pytest.raises(ValidationError):
        AxisGeometry(rest_length_mm=200.0, stroke_min_mm=10.0, stroke_max_mm=5.0)
    with pytest.raises(ValidationError):
        AxisGeometry(rest_length_mm=200.0, sign=2)
    with pytest.raises(ValidationError):
        AxisMap(axes=())
    assert len(AxisMap(axes=(geo,) * 9).lengths_to_positions([200.0] * 9)) == 9  # N cables
