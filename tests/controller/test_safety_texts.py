"""Every safety event the controller can record has plain words: what happened, what to do."""

from __future__ import annotations

from controller.safety import ACTIONS, Action, Kind
from controller.safety_texts import SAFETY_TEXTS, describe


def test_every_kind_the_supervisor_can_emit_has_a_text() -> None:
    kinds = {kind.value for kind in Kind} | {"controller_restart"}
    assert set(SAFETY_TEXTS) == kinds
    assert set(ACTIONS) == set(Kind)


def test_the_texts_are_plain_words_not_codes() -> None:
    for kind, text in SAFETY_TEXTS.items():
        assert text.title and text.happened and text.todo
        for part in (text.title, text.happened, text.todo):
            assert "_" not in part, f"{kind}: a code in the text: {part!r}"
            assert part[0].isupper() and part == part.strip()
        assert text.happened.endswith(".") and text.todo.endswith(".")


def test_what_to_do_matches_what_the_robot_did() -> None:
    for kind in Kind:
        text = SAFETY_TEXTS[kind.value]
        if ACTIONS[kind] in (Action.FAULT, Action.ESTOP):
            assert "Reset the robot" in text.todo, kind
        if ACTIONS[kind] is Action.HOLD:
            assert "holding" in text.happened, kind
        if ACTIONS[kind] is Action.NONE:
            assert "went on" in text.happened, kind


def test_an_unknown_kind_gets_a_text_that_names_it() -> None:
    text = describe("made_up_kind")
    assert "made_up_kind" in text.title
    assert describe("spasm") is SAFETY_TEXTS["spasm"]
