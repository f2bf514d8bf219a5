"""Pure verdicts of commissioning: the force tare and the direction and scale check. No I/O."""

from __future__ import annotations

import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

MIN_TARE_SAMPLES: Final = 10
MAX_CROSSTALK_FRACTION: Final = 0.1
"""An actuator that is not commanded may move at most this fraction of the check's travel."""


@dataclass(frozen=True, slots=True)
class Tare:
    """The force at rest: ``offset_n`` (mean), ``noise_n`` (sample standard deviation), from
    ``samples`` distinct sensor samples."""

    offset_n: float
    noise_n: float
    samples: int


def tare(forces_n: Sequence[float], noise_limit_n: float, max_offset_n: float) -> Tare:
    """The tare of the force samples taken at rest (N).

    Raises ValueError, stating the reason for the engineer, when there are fewer than
    ``MIN_TARE_SAMPLES`` samples, a non-finite one, a noise above ``noise_limit_n`` or an
    offset beyond ``max_offset_n`` (someone touching the pedal, a sensor out of its zero).
    """
    if len(forces_n) < MIN_TARE_SAMPLES:
        raise ValueError(
            f"only {len(forces_n)} force samples at rest, {MIN_TARE_SAMPLES} needed: "
            "is the force sensor delivering?"
        )
    if not all(math.isfinite(force) for force in forces_n):
        raise ValueError("the force sensor reported an invalid (non-finite) reading at rest")
    offset = statistics.fmean(forces_n)
    noise = statistics.stdev(forces_n)
    if noise > noise_limit_n:
        raise ValueError(
            f"force noise {noise:.2f} N at rest is above the device's {noise_limit_n:g} N: "
            "check the sensor's wiring and shielding, and that nobody touches the pedal"
        )
    if abs(offset) > max_offset_n:
        raise ValueError(
            f"force offset {offset:.1f} N at rest is beyond ±{max_offset_n:g} N: is something "
            "pressing on the pedal, or the amplifier out of its zero?"
        )
    return Tare(offset, noise, len(forces_n))


@dataclass(frozen=True, slots=True)
class AxisCheck:
    """One actuator's direction and scale check: commanded and measured travel (mm), their
    ``ratio``, the confirmed ``sign`` (±1) and the largest travel of the other actuators."""

    actuator: int
    commanded_mm: float
    measured_mm: float
    ratio: float
    sign: int
    crosstalk_mm: float


def axis_check(
    actuator: int,
    commanded_mm: float,
    start_mm: Sequence[float],
    end_mm: Sequence[float],
    tolerance: float,
) -> AxisCheck:
    """The verdict of moving ``actuator`` (1..3) by ``commanded_mm`` from lengths ``start_mm``
    to ``end_mm`` (mm, actuators 1..3).

    Raises ValueError, stating the reason, when the encoder counted against the commanded
    direction (a wrong sign), the travel is off by more than ``tolerance`` (a wrong counts per
    mm), or another actuator moved (swapped wiring or node ids).
    """
    index = actuator - 1
    measured = end_mm[index] - start_mm[index]
    if commanded_mm == 0.0 or not math.isfinite(measured):
        raise ValueError(f"actuator {actuator}: no usable travel (measured {measured} mm)")
    ratio = measured / commanded_mm
    others = [abs(end_mm[i] - start_mm[i]) for i in range(3) if i != index]
    crosstalk = max(others)
    sign = 1 if ratio > 0 else -1
    check = AxisCheck(actuator, commanded_mm, measured, ratio, sign, crosstalk)
    if crosstalk > MAX_CROSSTALK_FRACTION * abs(commanded_mm):
        moved = [
            i + 1 for i in range(3) if i != index and abs(end_mm[i] - start_mm[i]) == crosstalk
        ]
        raise ValueError(
            f"actuator {actuator} was commanded but actuator {moved[0]} moved {crosstalk:.2f} mm: "
            "are the drives' node ids or motor cables swapped?"
        )
    if sign < 0:
        raise ValueError(
            f"actuator {actuator}: commanded {commanded_mm:+.2f} mm, the encoder counted "
            f"{measured:+.2f} mm: the sign in the device file is wrong for this actuator"
        )
    if abs(ratio - 1.0) > tolerance:
        raise ValueError(
            f"actuator {actuator}: commanded {commanded_mm:+.2f} mm, the encoder counted "
            f"{measured:+.2f} mm (×{ratio:.3f}): check counts_per_mm in the device file"
        )
    return check
