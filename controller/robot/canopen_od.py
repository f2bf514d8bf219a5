"""Typed access to the parts of the ``canopen`` library's object model that are untyped or
typed as unions there (SDO entries, PDO maps), shared by the driver and the drive simulator."""

from __future__ import annotations

from canopen.node.base import BaseNode
from canopen.pdo.base import PdoBase, PdoMap
from canopen.sdo.base import SdoArray, SdoRecord, SdoVariable

__all__ = ["pdo_maps", "read_pdos", "save_pdos", "sdo_entry"]


def sdo_entry(node: BaseNode, index: int, subindex: int | None = None) -> SdoVariable:
    """The SDO variable ``index`` (a plain object) or ``index:subindex`` (in a record or array).

    Raises ``KeyError`` when the object dictionary has no such variable."""
    sdo = node.sdo  # type: ignore[attr-defined]  # both node kinds have one
    entry = sdo[index]
    if subindex is not None:
        if not isinstance(entry, SdoRecord | SdoArray):
            raise KeyError(f"0x{index:04X} has no sub-indices")
        entry = entry[subindex]
    if not isinstance(entry, SdoVariable):
        raise KeyError(f"0x{index:04X} is not a variable")
    return entry


def pdo_maps(pdos: PdoBase) -> dict[int, PdoMap]:
    """The PDO maps of a node's RPDO or TPDO set, by PDO number (1, 2, ...)."""
    maps = pdos.map
    if maps is None:
        raise KeyError("this node has no PDOs of that kind")
    return {int(number): pdo for number, pdo in maps.items()}


def read_pdos(pdos: PdoBase, *, from_od: bool = False) -> None:
    """Read a PDO set's configuration (by SDO, or from the object dictionary's defaults)."""
    pdos.read(from_od=from_od)  # type: ignore[no-untyped-call]


def save_pdos(pdos: PdoBase) -> None:
    """Write a PDO set's configuration to the node by SDO."""
    pdos.save()  # type: ignore[no-untyped-call]
