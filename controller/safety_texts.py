"""What each safety event means, in plain words for the therapist: what happened, what to do.

One entry per event kind the controller can record (every ``controller.safety.Kind`` and the
journal's ``controller_restart``); a test checks that none is missing. The technical code
(``kind``) and its one-line figures (``message``) stay in the record; the dashboard shows these
words above them. Pure data, no I/O: the backend attaches the text to each safety event it
serves (API and live stream), so the UI never keeps its own copy.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

__all__ = ["SAFETY_TEXTS", "SafetyText", "describe"]


@dataclass(frozen=True, slots=True)
class SafetyText:
    """A safety event for people: a short title, what happened, what to do now."""

    title: str
    happened: str
    todo: str


_RESET: Final = "Check the patient and the robot, then press Reset the robot and start again."

SAFETY_TEXTS: Final[dict[str, SafetyText]] = {
    "non_finite": SafetyText(
        "Invalid sensor value",
        "A sensor or the controller produced a value that is not a number, so the robot "
        "stopped at once.",
        "Check the sensor cables and connectors. " + _RESET,
    ),
    "mcf_limit": SafetyText(
        "Force too high",
        "The force between the patient's leg and the pedal went above the allowed limit, so "
        "the robot stopped at once.",
        "Check the patient's leg and comfort. If the limit is too low for this patient, plan "
        "the session with a higher one. " + _RESET,
    ),
    "force_saturated": SafetyText(
        "Force sensor at its limit",
        "The force sensor reached the end of its measuring range: the real force is unknown, "
        "so the robot stopped.",
        "Check the patient's leg and that nothing presses on the pedal. " + _RESET,
    ),
    "stale_position": SafetyText(
        "Position readings stopped",
        "The robot stopped sending fresh actuator positions, so it was stopped.",
        "Check the robot's power and cables (or restart the simulator). " + _RESET,
    ),
    "stale_force": SafetyText(
        "Force readings stopped",
        "The force sensor stopped sending fresh readings, so the robot was stopped.",
        "Check the force sensor's cable and power. " + _RESET,
    ),
    "frozen_force": SafetyText(
        "Force sensor frozen",
        "The force reading stayed exactly the same for too long, which a working sensor never "
        "does, so the robot was stopped.",
        "Check the force sensor and its cable. " + _RESET,
    ),
    "stroke_limit": SafetyText(
        "Actuator at its end stop",
        "An actuator reached the end of its travel, so the robot stopped.",
        "Check that the pedal can move freely and nothing blocks the linkage. " + _RESET,
    ),
    "position_error": SafetyText(
        "Pedal too far from the path",
        "The pedal moved too far away from the planned path, so the robot stopped.",
        "Check the patient's leg position and that nothing holds the pedal. " + _RESET,
    ),
    "kinematics": SafetyText(
        "Position out of reach",
        "The pedal position could not be computed or reached safely, so the robot stopped.",
        "Check the pedal and the linkage; plan the path inside the workspace. " + _RESET,
    ),
    "runaway": SafetyText(
        "Unexpected movement",
        "An actuator moved faster than it was told to (or with the power off), so the robot "
        "was stopped.",
        "Do not continue. Check the patient, then have the drives checked. " + _RESET,
    ),
    "stall": SafetyText(
        "Movement blocked",
        "An actuator did not follow its command: something may block the pedal or the leg, so "
        "the robot was stopped.",
        "Check the patient's leg and that nothing blocks the pedal. " + _RESET,
    ),
    "deadline_streak": SafetyText(
        "Controller too slow",
        "The control computer missed its timing several times in a row; a real robot must not "
        "move on late commands, so it was stopped.",
        "Close other programs on the control computer. " + _RESET,
    ),
    "deadline_warning": SafetyText(
        "Controller was slow (simulator)",
        "The control computer missed its timing several times in a row. The simulated robot "
        "endangers no one, so the session went on.",
        "Nothing needed now. If it happens often, close other programs on this computer.",
    ),
    "drive_fault": SafetyText(
        "Drive fault",
        "A motor drive reported a fault (or could not be switched on), so the robot stopped.",
        "Check the drive's power and cables. " + _RESET,
    ),
    "loop_stall": SafetyText(
        "Controller stalled",
        "The control program stopped running for a moment; the watchdog stopped the motors.",
        "Close other programs on the control computer. " + _RESET,
    ),
    "link_lost": SafetyText(
        "Connection to the server lost",
        "The robot lost its connection to the server, so it slowed to a stop and is holding.",
        "Wait for the connection to return, then press Resume (or Stop to end the session).",
    ),
    "journal_failed": SafetyText(
        "Robot cannot save data",
        "The robot's computer could not write the session's data to its disk (it may be full "
        "or failing), so the session slowed to a stop and is holding. Data not yet on the "
        "server is kept in memory.",
        "Keep the controller running until the server has received the data, then press Stop. "
        "Free space on (or repair) the robot computer's disk and restart the controller.",
    ),
    "estop_request": SafetyText(
        "Emergency stop",
        "Someone pressed an emergency stop button, so the robot stopped at once.",
        "Check the patient. When it is safe, press Reset the robot.",
    ),
    "estop_input": SafetyText(
        "Robot emergency stop engaged",
        "The robot's own emergency stop is engaged (its button, or a stop sent to it), so the "
        "robot stopped at once.",
        "Check the patient. If the emergency stop button on the robot is pressed, release it; "
        "then press Reset the robot.",
    ),
    "spasm": SafetyText(
        "Spasm detected",
        "The patient pushed hard for a moment (a spasm), so the robot paused; it resumes "
        "slowly by itself after a short rest.",
        "Reassure the patient. You may Stop the session if spasms continue.",
    ),
    "spasm_limit": SafetyText(
        "Too many spasms",
        "There were too many spasms within a minute, so the session ended with a gentle stop.",
        "Let the patient rest. Plan a new session when they are ready.",
    ),
    "rom_limit": SafetyText(
        "Joint beyond its range",
        "The patient's hip or knee went further than the range of motion set for them, so the "
        "session ended with a gentle stop.",
        "Check the patient's leg and how they sit (the hip's position). Check the range of "
        "motion and the path before planning a new session.",
    ),
    "shutdown": SafetyText(
        "Controller shut down",
        "The robot's control program was closed during the session (for example Ctrl-C), so "
        "the session ended with a gentle stop.",
        "Restart the robot's controller (or helrr up), then plan a new session if needed.",
    ),
    "controller_restart": SafetyText(
        "Controller restarted",
        "The robot's control program ended during the session and was restarted; the session "
        "was closed with what had been saved.",
        "Check the patient and the robot, then plan a new session if needed.",
    ),
}
"""Every event kind → its plain-words text."""


def describe(kind: str) -> SafetyText:
    """The text of an event kind; an unknown kind gets a generic text naming it."""
    text = SAFETY_TEXTS.get(kind)
    if text is not None:
        return text
    return SafetyText(
        f"Safety event ({kind})",
        "The robot's safety checks reported an event this version has no description for.",
        "Check the patient and the robot; see the technical details below.",
    )
