"""The post-session questionnaire: one feeling, scored 1–5 (boredom 1 … frustration 5)."""

from __future__ import annotations

import datetime as dt
from typing import Any, Final

from pydantic import Field, ValidationInfo, field_validator

from backend.models import Feeling
from backend.schemas.common import MultiLineText, RequestModel, ResponseModel

FEELING_SCORES: Final[dict[Feeling, int]] = {
    "boredom": 1,
    "relaxation": 2,
    "excitement": 3,
    "stress": 4,
    "frustration": 5,
}
SCORE_FEELINGS: Final[dict[int, Feeling]] = {score: f for f, score in FEELING_SCORES.items()}
MAX_COMMENT_CHARS: Final = 2000


class QuestionnaireIn(RequestModel):
    """The answer: give the feeling, the score or both — they must agree (boredom 1,
    relaxation 2, excitement 3, stress 4, frustration 5)."""

    feeling: Feeling | None = None
    score: int | None = Field(default=None, ge=1, le=5, validate_default=True)
    comment: MultiLineText | None = Field(default=None, max_length=MAX_COMMENT_CHARS)

    @classmethod
    def complete_json_schema(cls, schema: dict[str, Any]) -> None:
        """One agreeing pair per feeling: its name, its score or both (never neither)."""
        schema["anyOf"] = [
            {
                "properties": {
                    "feeling": {"enum": [feeling, None]},
                    "score": {"enum": [score, None]},
                },
                "anyOf": [
                    {"required": ["feeling"], "properties": {"feeling": {"const": feeling}}},
                    {"required": ["score"], "properties": {"score": {"const": score}}},
                ],
            }
            for feeling, score in FEELING_SCORES.items()
        ]

    @field_validator("score")
    @classmethod
    def _consistent(cls, score: int | None, info: ValidationInfo) -> int | None:
        # Runs after ``feeling`` (declared first); a bad feeling is absent from info.data.
        if "feeling" not in info.data:
            return score
        feeling: Feeling | None = info.data["feeling"]
        if feeling is None and score is None:
            raise ValueError("give the feeling or the score (1-5)")
        if feeling is not None and score is not None and score != FEELING_SCORES[feeling]:
            raise ValueError(
                f"{score} does not match feeling {feeling!r} (scored {FEELING_SCORES[feeling]})"
            )
        return score

    @property
    def resolved(self) -> tuple[Feeling, int]:
        """The (feeling, score) pair, completing whichever was left out."""
        if self.feeling is not None:
            return self.feeling, FEELING_SCORES[self.feeling]
        assert self.score is not None  # the validator requires one of the two
        return SCORE_FEELINGS[self.score], self.score


class QuestionnairePublic(ResponseModel):
    session_id: int
    feeling: Feeling
    score: int
    comment: str | None
    answered_by_id: int | None
    answered_at: dt.datetime
