"""The participation package's shared scalars, array type and errors (imported by every module).

Errors::

    ParticipationError (ValueError)
     ├── DatasetError      records that cannot make a dataset (missing or non-finite values)
     └── ModelError        a model that cannot be fitted or used as asked
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

__all__ = ["SCORE_MAX", "SCORE_MIN", "Array", "DatasetError", "ModelError", "ParticipationError"]

Array = npt.NDArray[np.float64]

SCORE_MIN = 1.0
"""Lowest questionnaire score (boredom)."""
SCORE_MAX = 5.0
"""Highest questionnaire score (frustration)."""


class ParticipationError(ValueError):
    """Base of the participation package's errors; the message names the field or option."""


class DatasetError(ParticipationError):
    """Session records that cannot make a dataset: a missing score where one is needed, a
    non-finite or non-positive feature, an unknown column."""


class ModelError(ParticipationError):
    """A model that cannot be fitted as asked (too few sessions, a bad hyperparameter)."""
