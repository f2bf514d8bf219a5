"""What the controller tells the view, what the view asks the controller, and their wire formats.

Three messages cross the process boundary:

- ``ViewSetup`` (controller → view, once at start and whenever it changes): the robot's name,
  geometry, hard limits and whether it is simulated. JSON.
- ``ViewSnapshot`` (controller → view, ≤ 60 Hz): the immutable state the scene draws. A fixed
  little-endian ``struct`` of the numbers followed by a JSON tail with the slowly changing
  fields (state, phase, mode, direction, trajectory, FPVC parameters). ``SnapshotEncoder`` keeps
  the encoded tail while those fields stay the same, so that encoding a snapshot on the control
  loop's thread is one ``struct.pack`` and a comparison (no JSON per tick, DESIGN.md §2).
- ``ViewRequest`` (view → controller): a discriminated union of typed requests (pydantic,
  frozen, extra fields forbidden), JSON. The GUI can ask for a mode, a direction, FPVC
  parameters, pause/resume/stop/emergency stop and, in simulation, a virtual-patient strength
  or a manual push/pull force. It cannot reset a latched fault or emergency stop: DESIGN.md §2
  wants that reset explicit and authenticated, and the view has no authentication.

Frames and units follow DESIGN.md §5 and ``controller.telemetry``: {O-XYZ}, millimetres, N,
mm/s; MCF positive = push. Malformed bytes raise ``ViewProtocolError`` naming the field; a
decoder never returns a half-read message.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import asdict, dataclass, fields
from typing import Annotated, Any, Final, Literal, TypeAlias

from pydantic import BaseModel, ConfigDict, Field, RootModel, ValidationError

from controller.device import DeviceConfig, HardLimits
from controller.fpvc import Direction, FPVCParams
from controller.kinematics import Geometry, Vec3
from controller.trajectory import Circle, Line, TrajectoryError

__all__ = [
    "MAX_MANUAL_FORCE_N",
    "MAX_PATIENT_STRENGTH_N",
    "EStop",
    "Mode",
    "Pause",
    "Resume",
    "SetDirection",
    "SetMode",
    "SetParams",
    "SimManualForce",
    "SimPatientStrength",
    "SnapshotDecoder",
    "SnapshotEncoder",
    "Stop",
    "ViewProtocolError",
    "ViewRequest",
    "ViewSetup",
    "ViewSnapshot",
    "decode_request",
    "decode_setup",
    "decode_snapshot",
    "encode_request",
    "encode_setup",
    "encode_snapshot",
    "message_kind",
]

Mode = Literal["motomed", "cpm"]
"""Training mode: MOTomed (continuous circle, direction set by the session) or CPM (line
segment, direction from the MCF sign)."""

MAX_MANUAL_FORCE_N: Final = 300.0
"""Largest manual push/pull force the view may ask the simulator for, N (the simulated force
sensor saturates at ±300 N, DESIGN.md §2)."""

MAX_PATIENT_STRENGTH_N: Final = 300.0
"""Largest virtual-patient strength the view may ask for, N (the sensor's range)."""

_MAGIC: Final = b"HV"
_VERSION: Final = 1
_KIND_SNAPSHOT: Final = 1
_KIND_SETUP: Final = 2

# magic, version, kind | tick, t_s | lengths 1-3 | pedal x, y, z | mcf raw, mcf filtered,
# error, speed, v_t, path phase | cycles, flags; the JSON tail follows.
_SNAPSHOT_STRUCT: Final = struct.Struct("<2sBBqd3d3d6diI")
_SETUP_PREFIX: Final = struct.pack("<2sBB", _MAGIC, _VERSION, _KIND_SETUP)


class ViewProtocolError(ValueError):
    """Bytes that are not a valid view message; the message names the field or the problem."""


@dataclass(frozen=True, slots=True)
class ViewSnapshot:
    """One immutable picture of the controller for the view (the telemetry sample's view subset).

    Fields:
        tick: control tick k.
        t_s: time since session start, s.
        state: controller state name (``controller.states.State`` value).
        phase: program phase name (a key of ``controller.states.PHASE_CODES``: "approach",
            "warmup", "active", "cooldown"), or "" outside a session.
        mode: training mode.
        direction: MOTomed direction seen from +X ("ccw" turns +Y toward +Z).
        lengths_mm: measured actuator lengths l01, l02, l03 pin to pin, mm.
        pedal_mm: pedal centre F in {O-XYZ} from forward kinematics, mm.
        mcf_raw_n: contact force as measured, N, positive = push.
        mcf_filtered_n: Kalman-filtered contact force, N.
        error_mm: signed trajectory error, mm (positive outside the circle / below the line).
        speed_mm_s: pedal speed |Ḟ|, mm/s, ≥ 0.
        v_t_mm_s: desired tangential velocity, signed along +tangent, mm/s.
        path_phase: position along the path in [0, 1).
        cycles: completed cycles.
        flags: robot and supervisor flag bits (``RobotFlags``).
        trajectory: the reference trajectory (travels as its defining numbers: a circle's
            centre, radius and normal, or a line's P₀, direction and segment length).
        params: the FPVC parameters in force.

    Non-finite numbers are carried as they are (the view shows them as missing); the snapshot
    is a report, never a command.
    """

    tick: int
    t_s: float
    state: str
    phase: str
    mode: Mode
    direction: Direction
    lengths_mm: Vec3
    pedal_mm: Vec3
    mcf_raw_n: float
    mcf_filtered_n: float
    error_mm: float
    speed_mm_s: float
    v_t_mm_s: float
    path_phase: float
    cycles: int
    flags: int
    trajectory: Circle | Line
    params: FPVCParams


@dataclass(frozen=True, slots=True)
class ViewSetup:
    """What the view needs to know once about the robot it shows.

    Fields:
        robot_name: the device's name.
        geometry: link lengths and stroke window, mm.
        limits: the device's hard limits (the GUI bounds its sliders with them).
        simulated: True for the simulator (the GUI then shows the virtual-patient controls).
        hip_mm: the patient's hip centre in {O-XYZ}, mm, when known (the simulator's virtual
            patient); the MCF arrow is drawn along the leg axis hip → pedal. None: along the
            link DF, the robot's stand-in for the leg axis.
        patient_strength_n: the virtual patient's strength at start, N, when simulated (the
            GUI's strength slider starts there); None when unknown.
    """

    robot_name: str
    geometry: Geometry
    limits: HardLimits
    simulated: bool
    hip_mm: Vec3 | None = None
    patient_strength_n: float | None = None

    @classmethod
    def from_device(
        cls,
        device: DeviceConfig,
        hip_mm: Vec3 | None = None,
        patient_strength_n: float | None = None,
    ) -> ViewSetup:
        """The setup of a device file: its name, geometry, limits, sim iff driver "sim"; the
        hip centre (mm) and the patient's strength (N) if the caller knows them (the virtual
        patient's profile)."""
        return cls(
            robot_name=device.name,
            geometry=device.geometry,
            limits=device.limits,
            simulated=device.driver == "sim",
            hip_mm=hip_mm,
            patient_strength_n=patient_strength_n,
        )


# --- Requests (view → controller) ----------------------------------------------------------

#: The header the backend's authenticated proxy sets on the view's WebSocket handshake: the
#: signed-in user's username. viser binds 127.0.0.1, so only the proxy (or someone already on
#: the host) can reach it; a browser's own headers are never forwarded.
VIEW_USER_HEADER: Final = "X-Helrr-User"


class _Request(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    by: str | None = Field(
        default=None,
        max_length=64,
        description="the signed-in user who used the control, as the backend's authenticated "
        "proxy names them (VIEW_USER_HEADER); None for a browser that came another way",
    )


class SetMode(_Request):
    """Switch the training mode (takes effect as the controller's session rules allow)."""

    kind: Literal["set_mode"] = "set_mode"
    mode: Mode


class SetDirection(_Request):
    """Set the MOTomed direction seen from +X ("ccw" turns +Y toward +Z)."""

    kind: Literal["set_direction"] = "set_direction"
    direction: Direction


class SetParams(_Request):
    """Apply new FPVC parameters (the controller validates them against its hard limits)."""

    kind: Literal["set_params"] = "set_params"
    params: FPVCParams


class Pause(_Request):
    """Pause the running session (the robot ramps to a stop and holds)."""

    kind: Literal["pause"] = "pause"


class Resume(_Request):
    """Resume a paused session."""

    kind: Literal["resume"] = "resume"


class Stop(_Request):
    """End the session with a controlled stop."""

    kind: Literal["stop"] = "stop"


class EStop(_Request):
    """Emergency stop: zero command now, latched until an authenticated reset."""

    kind: Literal["estop"] = "estop"


class SimPatientStrength(_Request):
    """Simulation only: the virtual patient's strength, N (``PatientProfile.strength_n``: its
    largest voluntary force at the start of a task)."""

    kind: Literal["sim_patient_strength"] = "sim_patient_strength"
    strength_n: float = Field(ge=0.0, le=MAX_PATIENT_STRENGTH_N, allow_inf_nan=False)


class SimManualForce(_Request):
    """Simulation only: a manual force on the pedal along the sensor axis, N (+ = push)."""

    kind: Literal["sim_manual_force"] = "sim_manual_force"
    force_n: float = Field(ge=-MAX_MANUAL_FORCE_N, le=MAX_MANUAL_FORCE_N, allow_inf_nan=False)


ViewRequest: TypeAlias = Annotated[
    SetMode
    | SetDirection
    | SetParams
    | Pause
    | Resume
    | Stop
    | EStop
    | SimPatientStrength
    | SimManualForce,
    Field(discriminator="kind"),
]
"""Every request the view can send; ``kind`` tells them apart."""


class _RequestEnvelope(RootModel[ViewRequest]):
    """Parses any ViewRequest by its ``kind`` (a RootModel keeps the union typed for mypy)."""


def _describe(exc: ValidationError) -> str:
    parts = []
    for error in exc.errors():
        where = ".".join(str(part) for part in error["loc"]) or "value"
        parts.append(f"{where}: {error['msg']}")
    return "; ".join(parts)


def encode_request(request: ViewRequest) -> bytes:
    """A request as compact JSON bytes (UTF-8), e.g. ``{"kind":"pause"}`` or
    ``{"by":"alice","kind":"pause"}`` (``by`` only when a user is known)."""
    return request.model_dump_json(exclude=None if request.by is not None else {"by"}).encode()


def decode_request(data: bytes) -> ViewRequest:
    """Parse and validate a request.

    Raises:
        ViewProtocolError: not JSON, an unknown ``kind``, a missing or extra field, or a value
            outside its range (the message names the field).
    """
    try:
        return _RequestEnvelope.model_validate_json(data).root
    except ValidationError as exc:
        raise ViewProtocolError(f"bad view request: {_describe(exc)}") from exc


# --- Setup -----------------------------------------------------------------------------------


def encode_setup(setup: ViewSetup) -> bytes:
    """The setup as a tagged JSON message."""
    body = {
        "robot_name": setup.robot_name,
        "geometry": asdict(setup.geometry),
        "limits": asdict(setup.limits),
        "simulated": setup.simulated,
        "hip_mm": None if setup.hip_mm is None else list(setup.hip_mm),
        "patient_strength_n": setup.patient_strength_n,
    }
    return _SETUP_PREFIX + json.dumps(body, separators=(",", ":")).encode()


def _dataclass_from(cls: type[Any], value: object, where: str) -> Any:
    if not isinstance(value, dict):
        raise ViewProtocolError(f"bad view setup: {where} must be an object")
    names = {field.name for field in fields(cls)}
    unknown = sorted(set(value) - names)
    if unknown:
        raise ViewProtocolError(f"bad view setup: {where}.{unknown[0]} is not a known field")
    try:
        return cls(**value)
    except (TypeError, ValueError) as exc:
        raise ViewProtocolError(f"bad view setup: {where}: {exc}") from exc


def decode_setup(data: bytes) -> ViewSetup:
    """Parse and validate a setup message.

    Raises:
        ViewProtocolError: wrong prefix, not JSON, a missing or unknown field, or a geometry or
            limit the robot model refuses (the message names it).
    """
    if data[: len(_SETUP_PREFIX)] != _SETUP_PREFIX:
        raise ViewProtocolError("bad view setup: wrong message prefix or version")
    try:
        body = json.loads(data[len(_SETUP_PREFIX) :])
    except (ValueError, UnicodeDecodeError) as exc:
        raise ViewProtocolError(f"bad view setup: not JSON ({exc})") from exc
    if not isinstance(body, dict):
        raise ViewProtocolError("bad view setup: the body must be an object")
    for key in ("robot_name", "geometry", "limits", "simulated"):
        if key not in body:
            raise ViewProtocolError(f"bad view setup: {key} is missing")
    if not isinstance(body["robot_name"], str):
        raise ViewProtocolError("bad view setup: robot_name must be a string")
    if not isinstance(body["simulated"], bool):
        raise ViewProtocolError("bad view setup: simulated must be true or false")
    return ViewSetup(
        robot_name=body["robot_name"],
        geometry=_dataclass_from(Geometry, body["geometry"], "geometry"),
        limits=_dataclass_from(HardLimits, body["limits"], "limits"),
        simulated=body["simulated"],
        hip_mm=_optional_point(body.get("hip_mm"), "hip_mm"),
        patient_strength_n=_optional_strength(body.get("patient_strength_n")),
    )


def _optional_strength(value: object) -> float | None:
    if value is None:
        return None
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float)
        or not 0.0 <= value <= MAX_PATIENT_STRENGTH_N
    ):
        raise ViewProtocolError(
            f"bad view setup: patient_strength_n must be within 0–{MAX_PATIENT_STRENGTH_N:g} N "
            "or null"
        )
    return float(value)


def _optional_point(value: object, where: str) -> Vec3 | None:
    if value is None:
        return None
    if (
        not isinstance(value, list)
        or len(value) != 3
        or not all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            for v in value
        )
    ):
        raise ViewProtocolError(f"bad view setup: {where} must be 3 finite numbers or null")
    return (float(value[0]), float(value[1]), float(value[2]))


# --- Snapshot --------------------------------------------------------------------------------


class _TrajectoryModel(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    kind: Literal["circle", "line"]
    origin_mm: tuple[float, float, float]
    axis: tuple[float, float, float]
    size_mm: float


class _Tail(BaseModel):
    """The slowly changing part of a snapshot, as it travels."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    state: str = Field(min_length=1, max_length=32)
    phase: str = Field(max_length=32)
    mode: Mode
    direction: Direction
    trajectory: _TrajectoryModel
    params: FPVCParams


_TailKey = tuple[str, str, str, str, Circle | Line, FPVCParams]


def _tail_bytes(snapshot: ViewSnapshot) -> bytes:
    trajectory = snapshot.trajectory
    if isinstance(trajectory, Circle):
        path = {
            "kind": "circle",
            "origin_mm": list(trajectory.center),
            "axis": list(trajectory.normal),
            "size_mm": trajectory.radius_mm,
        }
    elif isinstance(trajectory, Line):
        path = {
            "kind": "line",
            "origin_mm": list(trajectory.point),
            "axis": list(trajectory.direction),
            "size_mm": trajectory.length_mm,
        }
    else:
        raise ValueError(f"trajectory must be a Circle or a Line, got {type(trajectory).__name__}")
    body = {
        "state": snapshot.state,
        "phase": snapshot.phase,
        "mode": snapshot.mode,
        "direction": snapshot.direction,
        "trajectory": path,
        "params": snapshot.params.model_dump(mode="json"),
    }
    return json.dumps(body, separators=(",", ":"), allow_nan=False).encode()


class SnapshotEncoder:
    """Encodes snapshots, re-encoding the JSON tail only when its fields change.

    Not thread-safe: one encoder per publishing thread (the control loop's).
    """

    __slots__ = ("_key", "_tail")

    def __init__(self) -> None:
        self._key: _TailKey | None = None
        self._tail = b""

    def encode(self, snapshot: ViewSnapshot) -> bytes:
        """The snapshot's wire bytes (header struct + JSON tail).

        Raises:
            ViewProtocolError: a number that does not fit its field (e.g. a negative flag
                word) or a non-finite number in the trajectory or the parameters.
        """
        key = (
            snapshot.state,
            snapshot.phase,
            snapshot.mode,
            snapshot.direction,
            snapshot.trajectory,
            snapshot.params,
        )
        # Tuple equality checks identity first, so an unchanged tail costs a few pointer
        # comparisons; a changed one is re-encoded once.
        if key != self._key:
            try:
                self._tail = _tail_bytes(snapshot)
            except ValueError as exc:
                raise ViewProtocolError(f"cannot encode snapshot tail: {exc}") from exc
            self._key = key
        lengths = snapshot.lengths_mm
        pedal = snapshot.pedal_mm
        try:
            header = _SNAPSHOT_STRUCT.pack(
                _MAGIC,
                _VERSION,
                _KIND_SNAPSHOT,
                snapshot.tick,
                snapshot.t_s,
                lengths[0],
                lengths[1],
                lengths[2],
                pedal[0],
                pedal[1],
                pedal[2],
                snapshot.mcf_raw_n,
                snapshot.mcf_filtered_n,
                snapshot.error_mm,
                snapshot.speed_mm_s,
                snapshot.v_t_mm_s,
                snapshot.path_phase,
                snapshot.cycles,
                snapshot.flags,
            )
        except struct.error as exc:
            raise ViewProtocolError(f"cannot encode snapshot: {exc}") from exc
        return header + self._tail


class SnapshotDecoder:
    """Decodes snapshots, parsing and validating the JSON tail only when its bytes change."""

    __slots__ = ("_tail", "_tail_bytes")

    def __init__(self) -> None:
        self._tail_bytes: bytes | None = None
        self._tail: tuple[str, str, Mode, Direction, Circle | Line, FPVCParams] | None = None

    def decode(self, data: bytes) -> ViewSnapshot:
        """Parse a snapshot.

        Raises:
            ViewProtocolError: too short, a wrong magic/version/kind, or a tail that is not
                valid (the message names the field).
        """
        size = _SNAPSHOT_STRUCT.size
        if len(data) <= size:
            raise ViewProtocolError(f"bad view snapshot: {len(data)} bytes, need more than {size}")
        values = _SNAPSHOT_STRUCT.unpack_from(data)
        if values[0] != _MAGIC or values[1] != _VERSION or values[2] != _KIND_SNAPSHOT:
            raise ViewProtocolError("bad view snapshot: wrong magic, version or message kind")
        tail_bytes = data[size:]
        if tail_bytes != self._tail_bytes or self._tail is None:
            try:
                tail = _Tail.model_validate_json(tail_bytes)
            except ValidationError as exc:
                raise ViewProtocolError(f"bad view snapshot: {_describe(exc)}") from exc
            trajectory = _build_trajectory(tail.trajectory)
            self._tail = (
                tail.state,
                tail.phase,
                tail.mode,
                tail.direction,
                trajectory,
                tail.params,
            )
            self._tail_bytes = tail_bytes
        state, phase, mode, direction, trajectory, params = self._tail
        return ViewSnapshot(
            tick=values[3],
            t_s=values[4],
            state=state,
            phase=phase,
            mode=mode,
            direction=direction,
            lengths_mm=(values[5], values[6], values[7]),
            pedal_mm=(values[8], values[9], values[10]),
            mcf_raw_n=values[11],
            mcf_filtered_n=values[12],
            error_mm=values[13],
            speed_mm_s=values[14],
            v_t_mm_s=values[15],
            path_phase=values[16],
            cycles=values[17],
            flags=values[18],
            trajectory=trajectory,
            params=params,
        )


def _build_trajectory(model: _TrajectoryModel) -> Circle | Line:
    try:
        if model.kind == "circle":
            return Circle(center=model.origin_mm, radius_mm=model.size_mm, normal=model.axis)
        return Line(point=model.origin_mm, direction=model.axis, length_mm=model.size_mm)
    except TrajectoryError as exc:
        raise ViewProtocolError(f"bad view snapshot: trajectory: {exc}") from exc


def encode_snapshot(snapshot: ViewSnapshot) -> bytes:
    """A snapshot's wire bytes (a fresh ``SnapshotEncoder``; keep one to reuse the tail)."""
    return SnapshotEncoder().encode(snapshot)


def decode_snapshot(data: bytes) -> ViewSnapshot:
    """Parse a snapshot (a fresh ``SnapshotDecoder``; keep one to reuse the tail)."""
    return SnapshotDecoder().decode(data)


def message_kind(data: bytes) -> Literal["snapshot", "setup"]:
    """Which controller → view message some bytes are, from their 4-byte prefix.

    Raises:
        ViewProtocolError: an unknown magic, version or kind.
    """
    if len(data) >= 4 and data[:2] == _MAGIC and data[2] == _VERSION:
        if data[3] == _KIND_SNAPSHOT:
            return "snapshot"
        if data[3] == _KIND_SETUP:
            return "setup"
    raise ViewProtocolError("unknown view message (wrong magic, version or kind)")
