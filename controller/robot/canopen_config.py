"""The ``[canopen]`` section of a device file: bus, node ids, EDS files, scaling, force sensor.

Pure parsing and validation (no CAN I/O); ``controller.device`` calls ``parse_canopen`` for a
device with ``driver = "canopen"``. Layout (docs/hardware.md explains each key)::

    [canopen]
    interface = "socketcan"        # python-can interface ("socketcan", "udp_multicast", ...)
    channel = "can0"               # python-can channel (a udp_multicast group address)
    bitrate = 1000000              # bit/s
    mode = "csv"                   # "csv": cyclic synchronous velocity (0x6060 = 9),
                                   # "pv": profile velocity (3), the fallback
    heartbeat_ms = 20              # each node's producer heartbeat time (0x1017), ms
    heartbeat_misses = 3           # a node silent this many heartbeat times is a fault
    sync_loss_periods = 10         # drives stop when SYNC stays away this many periods
    sdo_timeout_s = 0.3            # per SDO request at start-up, s
    [canopen.bus]                  # optional: further python-can keyword options (scalars)

    [[canopen.drives]]             # three tables, actuators 1, 2, 3 in order
    node_id = 1
    eds = "helrr-drive.eds"        # EDS/DCF file: beside the device file, else the shipped ones
    counts_per_mm = 1000.0         # position increments (0x6064) per mm; velocity in counts/s
    sign = 1                       # +1: counts rise as the actuator extends, -1: they fall
    zero_length_mm = 365.0         # actuator length pin to pin where the position reads 0

    [canopen.force]
    source = "node"                # "node": a CiA 404 analogue input node; "drive": an
                                   # analogue input (0x2400:01) of one of the drives
    node_id = 4                    # source = "node"
    eds = "helrr-force.eds"        # source = "node"
    drive = 3                      # source = "drive": the actuator whose drive reads it
    counts_per_n = 10.0            # analogue input counts per N
    sign = 1                       # +1: a push reads positive
    range_n = 300.0                # the sensor's range, ±N (saturation)
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Final, Literal

__all__ = [
    "BITRATES",
    "EDS_DIR",
    "CanopenConfig",
    "CanopenConfigError",
    "DriveConfig",
    "ForceConfig",
    "parse_canopen",
]

EDS_DIR: Final = Path(__file__).resolve().parent / "eds"
"""The EDS files shipped with the project (the simulated drive and force node)."""

BITRATES: Final = (10_000, 20_000, 50_000, 125_000, 250_000, 500_000, 800_000, 1_000_000)
"""CiA 301 bit rates."""

BusOption = str | int | float | bool


class CanopenConfigError(ValueError):
    """A ``[canopen]`` section that does not describe a usable bus; the text names the key."""


@dataclass(frozen=True)
class DriveConfig:
    """One CiA 402 drive: its node, its object dictionary and how counts map to mm.

    length_mm = zero_length_mm + sign · position_counts / counts_per_mm, and velocities
    in counts/s likewise (mm/s · counts_per_mm · sign).
    """

    node_id: int
    eds: Path
    counts_per_mm: float
    sign: int
    zero_length_mm: float

    def length_mm(self, position_counts: int) -> float:
        """Actuator length, mm, for a position actual value (counts)."""
        return self.zero_length_mm + self.sign * position_counts / self.counts_per_mm

    def position_counts(self, length_mm: float) -> int:
        """Position value (counts) for an actuator length, mm (rounded)."""
        return round(self.sign * (length_mm - self.zero_length_mm) * self.counts_per_mm)

    def velocity_mm_s(self, velocity_counts_s: int) -> float:
        """Actuator velocity, mm/s (+ = extending), for a velocity value in counts/s."""
        return self.sign * velocity_counts_s / self.counts_per_mm

    def velocity_counts_s(self, velocity_mm_s: float) -> int:
        """Velocity value in counts/s for an actuator velocity, mm/s (rounded)."""
        return round(self.sign * velocity_mm_s * self.counts_per_mm)


@dataclass(frozen=True)
class ForceConfig:
    """The force sensor: a node of its own or an analogue input of a drive."""

    source: Literal["node", "drive"]
    counts_per_n: float
    sign: int
    range_n: float
    node_id: int | None = None
    eds: Path | None = None
    drive: int | None = None
    """Actuator number 1–3 whose drive reads the sensor (source = "drive")."""

    def force_n(self, counts: int) -> float:
        """Force, N (+ = push), for an analogue input value."""
        return self.sign * counts / self.counts_per_n

    def counts(self, force_n: float) -> int:
        """Analogue input value for a force, N (rounded, not clipped)."""
        return round(self.sign * force_n * self.counts_per_n)


@dataclass(frozen=True)
class CanopenConfig:
    """The whole ``[canopen]`` section (see the module docstring)."""

    interface: str
    channel: str
    bitrate: int
    mode: Literal["csv", "pv"]
    heartbeat_ms: int
    heartbeat_misses: int
    sync_loss_periods: int
    sdo_timeout_s: float
    drives: tuple[DriveConfig, DriveConfig, DriveConfig]
    force: ForceConfig
    bus_options: Mapping[str, BusOption] = field(default_factory=lambda: MappingProxyType({}))

    @property
    def node_ids(self) -> tuple[int, ...]:
        """Every node on the bus: the drives, then the force node if it has one."""
        ids = tuple(drive.node_id for drive in self.drives)
        return ids if self.force.node_id is None else (*ids, self.force.node_id)


_TOP: Final = frozenset(
    {"interface", "channel", "bitrate", "mode", "heartbeat_ms", "heartbeat_misses"}
    | {"sync_loss_periods", "sdo_timeout_s", "bus", "drives", "force"}
)
_DRIVE: Final = frozenset({"node_id", "eds", "counts_per_mm", "sign", "zero_length_mm"})
_FORCE: Final = frozenset({"source", "node_id", "eds", "drive", "counts_per_n", "sign", "range_n"})


def _unknown(table: Mapping[str, object], known: frozenset[str], where: str) -> None:
    extra = sorted(set(table) - known)
    if extra:
        raise CanopenConfigError(f"unknown key {where}.{extra[0]}")


def _get(table: Mapping[str, object], key: str, where: str) -> object:
    if key not in table:
        raise CanopenConfigError(f"missing key {where}.{key}")
    return table[key]


def _int(table: Mapping[str, object], key: str, where: str, low: int, high: int, *,
         default: int | None = None) -> int:  # fmt: skip
    value = table.get(key, default) if default is not None else _get(table, key, where)
    if isinstance(value, bool) or not isinstance(value, int):
        raise CanopenConfigError(f"{where}.{key} must be an integer, got {value!r}")
    if not low <= value <= high:
        raise CanopenConfigError(f"{where}.{key} must be within {low}..{high}, got {value}")
    return value


def _positive(table: Mapping[str, object], key: str, where: str,
              default: float | None = None) -> float:  # fmt: skip
    value = table.get(key, default) if default is not None else _get(table, key, where)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise CanopenConfigError(f"{where}.{key} must be a number, got {value!r}")
    if not (math.isfinite(value) and value > 0.0):
        raise CanopenConfigError(f"{where}.{key} must be a finite number > 0, got {value}")
    return float(value)


def _text(table: Mapping[str, object], key: str, where: str) -> str:
    value = _get(table, key, where)
    if not isinstance(value, str) or not value.strip():
        raise CanopenConfigError(f"{where}.{key} must be a non-empty string, got {value!r}")
    return value


def _sign(table: Mapping[str, object], where: str) -> int:
    value = _get(table, "sign", where)
    if value not in (1, -1) or isinstance(value, bool):
        raise CanopenConfigError(f"{where}.sign must be 1 or -1, got {value!r}")
    return 1 if value == 1 else -1


def _eds(table: Mapping[str, object], where: str, directory: Path | None) -> Path:
    name = _text(table, "eds", where)
    path = Path(name)
    candidates = [path] if path.is_absolute() else []
    if not path.is_absolute():
        if directory is not None:
            candidates.append(directory / path)
        candidates.append(EDS_DIR / path)
    for candidate in candidates:
        if candidate.is_file():
            return candidate.resolve()
    raise CanopenConfigError(
        f"{where}.eds: no file {name!r} (looked in {', '.join(str(c) for c in candidates)})"
    )


def parse_canopen(table: Mapping[str, object], directory: Path | None = None) -> CanopenConfig:
    """Validate a ``[canopen]`` table.

    Args:
        table: the section as ``tomllib`` returns it.
        directory: the device file's folder, where relative EDS names are looked up first.

    Raises:
        CanopenConfigError: naming the missing, unknown or invalid key.
    """
    _unknown(table, _TOP, "canopen")
    bitrate = _int(table, "bitrate", "canopen", 10_000, 1_000_000)
    if bitrate not in BITRATES:
        raise CanopenConfigError(
            f"canopen.bitrate must be one of {', '.join(map(str, BITRATES))}, got {bitrate}"
        )
    mode = table.get("mode", "csv")
    if mode not in ("csv", "pv"):
        raise CanopenConfigError(f'canopen.mode must be "csv" or "pv", got {mode!r}')
    bus = table.get("bus", {})
    if not isinstance(bus, dict) or not all(
        isinstance(value, str | int | float | bool) for value in bus.values()
    ):
        raise CanopenConfigError("canopen.bus must be a table of scalar python-can options")
    drives_raw = _get(table, "drives", "canopen")
    if not isinstance(drives_raw, list) or len(drives_raw) != 3:
        raise CanopenConfigError("canopen.drives must be three [[canopen.drives]] tables")
    drives: list[DriveConfig] = []
    for number, raw in enumerate(drives_raw, start=1):
        where = f"canopen.drives[{number}]"
        if not isinstance(raw, dict):
            raise CanopenConfigError(f"{where} must be a table")
        _unknown(raw, _DRIVE, where)
        zero = _get(raw, "zero_length_mm", where)
        if isinstance(zero, bool) or not isinstance(zero, int | float) or not math.isfinite(zero):
            raise CanopenConfigError(f"{where}.zero_length_mm must be a finite number")
        drives.append(
            DriveConfig(
                node_id=_int(raw, "node_id", where, 1, 127),
                eds=_eds(raw, where, directory),
                counts_per_mm=_positive(raw, "counts_per_mm", where),
                sign=_sign(raw, where),
                zero_length_mm=float(zero),
            )
        )
    force_raw = _get(table, "force", "canopen")
    if not isinstance(force_raw, dict):
        raise CanopenConfigError("canopen.force must be a table")
    _unknown(force_raw, _FORCE, "canopen.force")
    source = force_raw.get("source")
    common = {
        "counts_per_n": _positive(force_raw, "counts_per_n", "canopen.force"),
        "sign": _sign(force_raw, "canopen.force"),
        "range_n": _positive(force_raw, "range_n", "canopen.force"),
    }
    if source == "node":
        if "drive" in force_raw:
            raise CanopenConfigError('canopen.force.drive is for source = "drive"')
        force = ForceConfig(
            "node",
            node_id=_int(force_raw, "node_id", "canopen.force", 1, 127),
            eds=_eds(force_raw, "canopen.force", directory),
            **common,  # type: ignore[arg-type]
        )
    elif source == "drive":
        if "node_id" in force_raw or "eds" in force_raw:
            raise CanopenConfigError('canopen.force.node_id and eds are for source = "node"')
        force = ForceConfig(
            "drive",
            drive=_int(force_raw, "drive", "canopen.force", 1, 3),
            **common,  # type: ignore[arg-type]
        )
    else:
        raise CanopenConfigError(f'canopen.force.source must be "node" or "drive", got {source!r}')
    config = CanopenConfig(
        interface=_text(table, "interface", "canopen"),
        channel=_text(table, "channel", "canopen"),
        bitrate=bitrate,
        mode="csv" if mode == "csv" else "pv",
        heartbeat_ms=_int(table, "heartbeat_ms", "canopen", 1, 65535, default=20),
        heartbeat_misses=_int(table, "heartbeat_misses", "canopen", 1, 100, default=3),
        sync_loss_periods=_int(table, "sync_loss_periods", "canopen", 2, 1000, default=10),
        sdo_timeout_s=_positive(table, "sdo_timeout_s", "canopen", default=0.3),
        drives=(drives[0], drives[1], drives[2]),
        force=force,
        bus_options=MappingProxyType(dict(bus)),
    )
    ids = config.node_ids
    if len(set(ids)) != len(ids):
        raise CanopenConfigError(f"canopen: node ids must differ, got {', '.join(map(str, ids))}")
    return config
