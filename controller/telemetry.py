"""The telemetry sample: one per control tick, stored and exported column by column.

This layout is the contract between the controller (producer), the robot link and the
backend (storage, CSV export). Chunks carry each column as a little-endian array of the
listed dtype (``numpy.ndarray.tobytes``); the CSV export writes the columns in this order
with these names. Frames: pedal position in {O-XYZ} of DESIGN.md §5, millimetres.

Sign conventions:
- ``v_n_mm_s`` is the magnitude of the normal velocity toward the closest trajectory point
  (Eq. 12, always ≥ 0).
- ``v_t_mm_s`` is signed along the trajectory's positive tangent (MOTomed: the session's
  direction; CPM: forward along +d).
- ``mcf_*_n`` is the man-machine contact force along the sensor axis, positive = push.
- ``error_mm`` is the signed trajectory error (positive outside the circle / below the line).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final


@dataclass(frozen=True, slots=True)
class Column:
    name: str
    dtype: str  # numpy dtype string, little-endian
    unit: str
    description: str


TELEMETRY_COLUMNS: Final[tuple[Column, ...]] = (
    Column("tick", "<i8", "1", "control tick k; time = k * period"),
    Column("t_s", "<f8", "s", "time since session start"),
    Column("state", "u1", "code", "controller state code (controller.states.STATE_CODES)"),
    Column("phase", "u1", "code", "program phase code: 0 warm-up, 1 active, 2 cool-down"),
    Column("flags", "<u4", "bits", "robot and supervisor flags (controller.robot.base.RobotFlags)"),
    Column("pedal_x_mm", "<f8", "mm", "pedal position F, X in {O-XYZ}"),
    Column("pedal_y_mm", "<f8", "mm", "pedal position F, Y in {O-XYZ}"),
    Column("pedal_z_mm", "<f8", "mm", "pedal position F, Z in {O-XYZ}"),
    Column("len1_mm", "<f8", "mm", "actuator 1 length, pin to pin"),
    Column("len2_mm", "<f8", "mm", "actuator 2 length, pin to pin"),
    Column("len3_mm", "<f8", "mm", "actuator 3 length, pin to pin"),
    Column("cmd1_mm_s", "<f8", "mm/s", "actuator 1 velocity command"),
    Column("cmd2_mm_s", "<f8", "mm/s", "actuator 2 velocity command"),
    Column("cmd3_mm_s", "<f8", "mm/s", "actuator 3 velocity command"),
    Column("vel1_mm_s", "<f8", "mm/s", "actuator 1 measured velocity"),
    Column("vel2_mm_s", "<f8", "mm/s", "actuator 2 measured velocity"),
    Column("vel3_mm_s", "<f8", "mm/s", "actuator 3 measured velocity"),
    Column("v_n_mm_s", "<f8", "mm/s", "desired normal speed toward the path (Eq. 12)"),
    Column("v_t_mm_s", "<f8", "mm/s", "desired tangential velocity, signed along +tangent"),
    Column("mcf_raw_n", "<f8", "N", "man-machine contact force as measured"),
    Column("mcf_filtered_n", "<f8", "N", "Kalman-filtered contact force"),
    Column("error_mm", "<f8", "mm", "signed trajectory error"),
    Column("path_phase", "<f8", "1", "position along the path in [0, 1)"),
    Column("cycles", "<i4", "1", "completed cycles"),
)

COLUMN_NAMES: Final[tuple[str, ...]] = tuple(column.name for column in TELEMETRY_COLUMNS)
COLUMN_INDEX: Final[dict[str, int]] = {name: i for i, name in enumerate(COLUMN_NAMES)}
