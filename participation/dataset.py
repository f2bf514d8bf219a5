"""Datasets of the participation model: one row per session, the questionnaire score as target.

A :class:`SessionRecord` is what a stored session contributes: the Eq. 21 features of the
Kalman-filtered MCF over its active phase (MAV, RMS, VAR as printed, ZC), the FPVC parameters
it ran with (k_l, F_i, V_lm), its mode, and — if the patient answered — the questionnaire
score (1 boredom … 5 frustration). Only the answer is read of a questionnaire: for synthetic
sessions, the virtual patient's hidden reasoning is never part of a record.

:func:`build_dataset` keeps the sessions with a score (the others are not training data, but
can still be predicted: :func:`prediction_dataset`). Models read named columns
(:data:`COLUMNS`): the raw features and parameters as the paper uses them, and a few derived
ones (logarithms, the mode as 0/1). Input normalisation is each model's own business and is
fitted on the data the model is fitted on — in cross-validation, the training folds only —
with :class:`MinMaxScaler` (MATLAB's ``mapminmax`` to [−1, 1], as PSO-BP code uses) or
scikit-learn's ``StandardScaler``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Final, Literal

import numpy as np
import numpy.typing as npt

from participation.errors import SCORE_MAX, SCORE_MIN, Array, DatasetError

__all__ = [
    "COLUMNS",
    "FEATURE_COLUMNS",
    "PAPER_INPUTS",
    "PARAM_COLUMNS",
    "Dataset",
    "MinMaxScaler",
    "Mode",
    "SessionRecord",
    "build_dataset",
    "paper_inputs",
    "prediction_dataset",
]

Mode = Literal["motomed", "cpm"]

FEATURE_COLUMNS: Final = ("mav_n", "rms_n", "var_n2", "zc")
"""The four Eq. 21 features (N, N, N², count), the paper's inputs."""

PARAM_COLUMNS: Final = ("k_l_mm_per_n_s", "f_i_n", "v_lm_mm_s")
"""The three FPVC parameters the paper varies (mm/(N·s), N, mm/s)."""

PAPER_INPUTS: Final = FEATURE_COLUMNS + PARAM_COLUMNS
"""The 7 inputs of the 7-9-1 network whose PSO search space has the paper's 82 dimensions."""


@dataclass(frozen=True, slots=True)
class SessionRecord:
    """One session as the participation model sees it.

    Attributes:
        session_id: the stored session's id (any hashable label for in-memory data).
        subject: the subject's pseudonymous code.
        mode: "motomed" or "cpm".
        mav_n, rms_n: MAV and RMS of the filtered MCF over the active phase, N (> 0).
        var_n2: VAR as Eq. 21 prints it, Σx²/(N−1), N² (> 0).
        zc: zero crossings (hysteresis count, 2 per push-pull cycle).
        k_l_mm_per_n_s, f_i_n, v_lm_mm_s: the FPVC parameters at the session's start.
        score: the questionnaire score 1–5, or None if not answered.
        active_s: running time of the active phase, s (None if unknown).
    """

    session_id: int | str
    subject: str
    mode: Mode
    mav_n: float
    rms_n: float
    var_n2: float
    zc: int
    k_l_mm_per_n_s: float
    f_i_n: float
    v_lm_mm_s: float
    score: int | None = None
    active_s: float | None = None


def _column(getter: Callable[[SessionRecord], float]) -> Callable[[Sequence[SessionRecord]], Array]:
    def column(records: Sequence[SessionRecord]) -> Array:
        return np.fromiter((getter(r) for r in records), dtype=np.float64, count=len(records))

    return column


COLUMNS: Final[Mapping[str, Callable[[Sequence[SessionRecord]], Array]]] = {
    "mav_n": _column(lambda r: r.mav_n),
    "rms_n": _column(lambda r: r.rms_n),
    "var_n2": _column(lambda r: r.var_n2),
    "zc": _column(lambda r: float(r.zc)),
    "k_l_mm_per_n_s": _column(lambda r: r.k_l_mm_per_n_s),
    "f_i_n": _column(lambda r: r.f_i_n),
    "v_lm_mm_s": _column(lambda r: r.v_lm_mm_s),
    "log_mav_n": _column(lambda r: math.log(r.mav_n)),
    "log_rms_n": _column(lambda r: math.log(r.rms_n)),
    "log_var_n2": _column(lambda r: math.log(r.var_n2)),
    "log_k_l": _column(lambda r: math.log(r.k_l_mm_per_n_s)),
    "log_v_lm": _column(lambda r: math.log(r.v_lm_mm_s)),
    "mode_cpm": _column(lambda r: 1.0 if r.mode == "cpm" else 0.0),
}
"""Every column a model may read, by name: the raw features and parameters, their natural
logarithms (``log_mav_n`` … ``log_v_lm``) and the mode (``mode_cpm``: 1 for CPM, 0 MOTomed)."""


def paper_inputs(include_params: bool = True) -> tuple[str, ...]:
    """The paper's inputs: the 4 features, plus the 3 FPVC parameters when ``include_params``."""
    return PAPER_INPUTS if include_params else FEATURE_COLUMNS


def _check_record(record: SessionRecord) -> None:
    label = f"session {record.session_id}"
    if record.mode not in ("motomed", "cpm"):
        raise DatasetError(f"{label}: mode must be 'motomed' or 'cpm', got {record.mode!r}")
    for name in ("mav_n", "rms_n", "var_n2", "k_l_mm_per_n_s", "v_lm_mm_s"):
        value = getattr(record, name)
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0.0):
            raise DatasetError(f"{label}: {name} must be a finite number > 0, got {value!r}")
    if not (math.isfinite(record.f_i_n) and record.f_i_n >= 0.0):
        raise DatasetError(f"{label}: f_i_n must be a finite number ≥ 0, got {record.f_i_n!r}")
    if record.zc < 0:
        raise DatasetError(f"{label}: zc must be ≥ 0, got {record.zc}")
    score = record.score
    if score is not None and not (SCORE_MIN <= score <= SCORE_MAX and int(score) == score):
        raise DatasetError(f"{label}: score must be an integer 1–5, got {score!r}")


@dataclass(frozen=True)
class Dataset:
    """Sessions in a fixed order, with their scores as the target.

    Attributes:
        records: the sessions.
        y: the scores as floats, shape (n,); NaN only in a :func:`prediction_dataset`.
    """

    records: tuple[SessionRecord, ...]
    y: Array

    def __len__(self) -> int:
        return len(self.records)

    def matrix(self, columns: Sequence[str]) -> Array:
        """The named columns as an (n, len(columns)) float array.

        Raises:
            DatasetError: an unknown column name.
        """
        parts = []
        for name in columns:
            builder = COLUMNS.get(name)
            if builder is None:
                raise DatasetError(f"unknown column {name!r}; known: {', '.join(COLUMNS)}")
            parts.append(builder(self.records))
        if not parts:
            return np.empty((len(self.records), 0))
        return np.column_stack(parts)

    @property
    def subjects(self) -> tuple[str, ...]:
        """The distinct subject codes, in order of first appearance."""
        return tuple(dict.fromkeys(r.subject for r in self.records))

    @property
    def modes(self) -> tuple[Mode, ...]:
        """The mode of each session."""
        return tuple(r.mode for r in self.records)

    def subset(self, indices: Iterable[int] | npt.NDArray[np.intp]) -> Dataset:
        """The sessions at ``indices`` (in that order)."""
        idx = np.asarray(indices if isinstance(indices, np.ndarray) else list(indices), np.intp)
        return Dataset(tuple(self.records[i] for i in idx.tolist()), self.y[idx])

    def for_subject(self, subject: str) -> Dataset:
        """The sessions of one subject (raises :class:`DatasetError` if it has none)."""
        idx = [i for i, r in enumerate(self.records) if r.subject == subject]
        if not idx:
            raise DatasetError(f"no sessions of subject {subject!r}")
        return self.subset(idx)


def build_dataset(records: Iterable[SessionRecord], subject: str | None = None) -> Dataset:
    """The training dataset of ``records``: the sessions with a questionnaire score.

    Args:
        records: session records (checked: finite positive features and parameters, a known
            mode, integer scores 1–5).
        subject: keep only this subject's sessions (None: all, the pooled dataset).

    Returns:
        the dataset, in the order given; sessions without a score are left out.

    Raises:
        DatasetError: a record with a bad value (naming the session and field).
    """
    kept: list[SessionRecord] = []
    for record in records:
        _check_record(record)
        if record.score is None or (subject is not None and record.subject != subject):
            continue
        kept.append(record)
    y = np.array([float(r.score) for r in kept if r.score is not None], dtype=np.float64)
    return Dataset(tuple(kept), y)


def prediction_dataset(records: Iterable[SessionRecord]) -> Dataset:
    """Records to predict, answered or not (``y`` is NaN where there is no score)."""
    kept = []
    for record in records:
        _check_record(record)
        kept.append(record)
    y = np.array([math.nan if r.score is None else float(r.score) for r in kept])
    return Dataset(tuple(kept), y.astype(np.float64))


class MinMaxScaler:
    """Linear map of each column from its fitted [min, max] to [−1, 1] (MATLAB ``mapminmax``).

    A column that is constant in the fitted data maps to 0. Values outside the fitted range map
    outside [−1, 1] (linearly: nothing is clipped).
    """

    __slots__ = ("_low", "_span")

    def __init__(self, low: Array, span: Array) -> None:
        self._low = low
        self._span = span

    @classmethod
    def fit(cls, x: Array) -> MinMaxScaler:
        """Fit to the columns of ``x`` (n, p); n ≥ 1."""
        x2 = np.atleast_2d(np.asarray(x, dtype=np.float64))
        if x2.shape[0] == 0:
            raise DatasetError("cannot fit a scaler to no samples")
        low = x2.min(axis=0)
        span = x2.max(axis=0) - low
        return cls(low, span)

    def transform(self, x: Array) -> Array:
        """``x`` (n, p) in the scaled units."""
        span = np.where(self._span > 0.0, self._span, 1.0)
        centred = np.where(self._span > 0.0, 2.0 * (x - self._low) / span - 1.0, 0.0)
        return np.asarray(centred, dtype=np.float64)

    def inverse(self, z: Array) -> Array:
        """Back from the scaled units (a constant column returns its fitted value)."""
        return np.asarray(self._low + (z + 1.0) * 0.5 * self._span, dtype=np.float64)
