"""Telemetry as CSV text, formatted a block of samples at a time with numpy (no I/O here).

Each column is written to its own resolution (:data:`COLUMN_DECIMALS`): integers in decimal,
floats rounded half-to-even at that many decimals with trailing zeros dropped (at least one
digit after the point), so the encoder's 0.01 mm reads ``431.4``, never ``431.40000000000003``.
The resolutions are at or below what each quantity is measured or computed to: actuator
lengths and pedal positions to 1 µm (the simulator's encoder resolves 10 µm), velocities to
0.001 mm/s (its velocity reading resolves 0.1 mm/s), forces to 1 mN, time to 1 µs, the path
phase to 1e-6 of a cycle. A non-finite sample is written ``nan``, ``inf`` or ``-inf``.

How it is fast: a column's values become scaled integers (``rint(v·10^d)``), their digits are
laid out in a fixed-width byte matrix (one field per column, padded with NUL), and the padding
is removed from the whole block with one boolean mask: row-major order keeps the text in order.
About 20 numpy operations per column per block instead of one Python call per value. A block
with a value too large for the scaled integers is formatted value by value (same text).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from controller.telemetry import COLUMN_NAMES, TELEMETRY_COLUMNS

COLUMN_DECIMALS: Final[dict[str, int]] = {
    "t_s": 6,
    "pedal_x_mm": 3,
    "pedal_y_mm": 3,
    "pedal_z_mm": 3,
    "len1_mm": 3,
    "len2_mm": 3,
    "len3_mm": 3,
    "cmd1_mm_s": 3,
    "cmd2_mm_s": 3,
    "cmd3_mm_s": 3,
    "vel1_mm_s": 3,
    "vel2_mm_s": 3,
    "vel3_mm_s": 3,
    "v_n_mm_s": 3,
    "v_t_mm_s": 3,
    "mcf_raw_n": 3,
    "mcf_filtered_n": 3,
    "error_mm": 3,
    "path_phase": 6,
}
"""Decimals of every float column; integer columns have none."""

if any(decimals not in (3, 6) for decimals in COLUMN_DECIMALS.values()):
    raise RuntimeError("COLUMN_DECIMALS: the fast path writes fractions of 3 or 6 digits")
_FLOAT_COLUMNS: Final = frozenset(c.name for c in TELEMETRY_COLUMNS if c.dtype.endswith("f8"))
if set(COLUMN_DECIMALS) != _FLOAT_COLUMNS:  # a new column must be given its resolution
    raise RuntimeError(f"COLUMN_DECIMALS must cover exactly {sorted(_FLOAT_COLUMNS)}")

SAFE_SCALED: Final = 2**50
"""Scaled values up to this are computed within a quarter unit (float64 has 53 bits)."""
_PAD: Final = 0
_ZERO: Final = ord("0")


def csv_header(names: Sequence[str] = COLUMN_NAMES) -> str:
    """The header row, with its line end."""
    return ",".join(names) + "\n"


def format_value(value: float | int, decimals: int | None) -> str:
    """One value as :func:`format_rows` writes it (the slow path, and the definition)."""
    if decimals is None:
        return str(int(value))
    number = float(value)
    if not math.isfinite(number):
        return "nan" if math.isnan(number) else ("inf" if number > 0 else "-inf")
    text = f"{number:.{decimals}f}".rstrip("0")
    if text.endswith("."):
        text += "0"
    return "0.0" if text == "-0.0" else text


def _group_tables() -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.uint8]]:
    """Three-digit groups as bytes: ``whole[g]`` is group g (0–999) in full (rows 0–999) or
    without its leading zeros (rows 1000–1999, for the leading group); ``trail[g]`` is g
    without its trailing zeros (the first digit always kept)."""
    full = [f"{g:03d}" for g in range(1000)]
    whole = np.zeros((2000, 3), dtype=np.uint8)
    trail = np.zeros((1000, 3), dtype=np.uint8)
    for g, text in enumerate(full):
        whole[g] = np.frombuffer(text.encode(), dtype=np.uint8)
        short = str(g).encode()
        whole[1000 + g, 3 - len(short) :] = np.frombuffer(short, dtype=np.uint8)
        kept = (text.rstrip("0") or "0").encode()
        trail[g, : len(kept)] = np.frombuffer(kept, dtype=np.uint8)
    whole[1000] = _PAD  # a leading group of 0 is no digit at all (0 itself is fixed after)
    return whole, trail


_WHOLE, _TRAIL = _group_tables()


def _width(values: npt.NDArray[np.int64]) -> int:
    """Digits of the largest value, rounded up to whole three-digit groups."""
    digits = 1 if len(values) == 0 else max(1, len(str(int(values.max()))))
    return 3 * ((digits + 2) // 3)


def _write_whole(
    out: npt.NDArray[np.uint8], start: int, width: int, values: npt.NDArray[np.int64]
) -> None:
    """Decimal digits of non-negative ``values`` right-aligned in ``out[:, start:start+width]``
    (``width`` a multiple of 3), leading zeros left as padding, zero written ``0``."""
    rest = values
    for position in range(start + width - 3, start - 3, -3):
        rest, group = np.divmod(rest, 1000)
        out[:, position : position + 3] = _WHOLE[group + np.where(rest == 0, 1000, 0)]
    out[values == 0, start + width - 1] = _ZERO


def _write_fraction(
    out: npt.NDArray[np.uint8], start: int, decimals: int, values: npt.NDArray[np.int64]
) -> None:
    """``decimals`` (3 or 6) digits of ``values`` (< 10^decimals) at ``out[:, start:]``,
    trailing zeros left as padding (the first digit always written)."""
    if decimals == 3:
        out[:, start : start + 3] = _TRAIL[values]
        return
    high, low = np.divmod(values, 1000)
    exact = low == 0
    out[:, start : start + 3] = np.where(exact[:, None], _TRAIL[high], _WHOLE[high])
    out[:, start + 3 : start + 6] = np.where(exact[:, None], _PAD, _TRAIL[low])


def _scaled_floats(
    values: npt.NDArray[np.float64], decimals: int
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]] | None:
    """``round(v·10^d)`` as integers, exactly as ``format_value`` rounds, and where v is
    finite; None when a value is too large for the fast path."""
    finite = np.isfinite(values)
    safe = np.where(finite, values, 0.0)
    product = safe * (10.0**decimals)
    scaled_f = np.rint(product)
    if len(scaled_f) and float(np.abs(scaled_f).max()) >= SAFE_SCALED:
        return None
    scaled = scaled_f.astype(np.int64)
    # The product v·10^d carries a rounding error of its own: where it lies that close to a
    # half, rint may round the other way than the exact decimal expansion of v does. Those
    # rows (rare) are rounded exactly, as format_value does.
    tolerance = 1e-6 + np.abs(product) * 2.0**-50
    near_half = np.abs(np.abs(product - scaled_f) - 0.5) < tolerance
    if near_half.any():
        for index in np.flatnonzero(near_half):
            scaled[index] = int(f"{float(safe[index]):.{decimals}f}".replace(".", ""))
    return scaled, finite


def format_rows(block: Mapping[str, npt.NDArray[Any]], names: Sequence[str]) -> bytes:
    """CSV rows (UTF-8, ``\\n`` line ends) of one block of samples, columns ``names``."""
    if not names:
        return b""
    n = len(block[names[0]])
    if n == 0:
        return b""
    plans: list[tuple[int | None, npt.NDArray[np.int64], npt.NDArray[np.int64] | None,
                      npt.NDArray[np.bool_], npt.NDArray[np.bool_] | None, int]] = []  # fmt: skip
    total = 0
    for name in names:
        values = block[name]
        decimals = COLUMN_DECIMALS.get(name)
        finite: npt.NDArray[np.bool_] | None = None
        if decimals is None:
            scaled = values.astype(np.int64, copy=False)
            if len(scaled) and (
                int(scaled.max()) >= SAFE_SCALED or int(scaled.min()) <= -SAFE_SCALED
            ):
                return _format_rows_slowly(block, names)
        else:
            found = _scaled_floats(values, decimals)
            if found is None:
                return _format_rows_slowly(block, names)
            scaled, finite = found
        negative = scaled < 0
        magnitude = np.abs(scaled)
        fraction: npt.NDArray[np.int64] | None = None
        if decimals is not None:
            magnitude, fraction = np.divmod(magnitude, 10**decimals)
        width = _width(magnitude)
        plans.append((decimals, magnitude, fraction, negative, finite, width))
        total += 1 + width + (0 if decimals is None else 1 + decimals) + 1
    out = np.zeros((n, total), dtype=np.uint8)
    offset = 0
    for index, (decimals, whole, fraction, negative, finite, width) in enumerate(plans):
        start = offset
        out[:, offset] = np.where(negative, ord("-"), _PAD)
        _write_whole(out, offset + 1, width, whole)
        offset += 1 + width
        if decimals is not None and fraction is not None:
            out[:, offset] = ord(".")
            _write_fraction(out, offset + 1, decimals, fraction)
            offset += 1 + decimals
        if finite is not None and not finite.all():
            values = block[names[index]]
            for row in np.flatnonzero(~finite):
                word = format_value(float(values[row]), decimals).encode()
                out[row, start:offset] = _PAD
                out[row, start : start + len(word)] = np.frombuffer(word, dtype=np.uint8)
        out[:, offset] = ord("\n") if index == len(plans) - 1 else ord(",")
        offset += 1
    text: bytes = out[out != _PAD].tobytes()
    return text


def _format_rows_slowly(block: Mapping[str, npt.NDArray[Any]], names: Sequence[str]) -> bytes:
    texts = [
        [format_value(value, COLUMN_DECIMALS.get(name)) for value in block[name].tolist()]
        for name in names
    ]
    return "".join(",".join(row) + "\n" for row in zip(*texts, strict=True)).encode()
