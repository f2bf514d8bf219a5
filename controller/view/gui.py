"""The view's GUI panel: every callback only enqueues a typed ``ViewRequest`` (STYLE.md item 10).

Controls:

- **Mode** (MOTomed / CPM) and **direction** (ccw / cw, MOTomed): a change is sent at once.
- **FPVC parameters**: one slider per numeric field of ``FPVCParams``, bounded by that field's
  validated range (``ge``/``gt``/``le``/``lt``; an open bound is moved in by one step), the speed
  cap also by the device's ``max_pedal_speed_mm_s``; one checkbox per boolean field; a preset
  menu that loads ``controller.fpvc.PRESETS`` into the controls. Edits are sent only by
  **Apply**, as one ``SetParams``: a dragged slider would otherwise record dozens of parameter
  changes in the session. **Revert** puts the controller's values back.
- **Pause / Resume / Stop / Emergency stop** buttons. There is no reset: clearing a latched
  fault or emergency stop needs an authenticated user (DESIGN.md §2), and the view has none.
- In simulation, the virtual patient's **strength** and a **manual push/pull** force on the
  pedal (with a Release button), each sent as it changes.

viser runs callbacks on its own threads; they touch nothing but the controls and the ``submit``
callable, which must be thread-safe and non-blocking (the view process passes a queue's
``put``). ``ControlPanel.sync`` shows the controller's mode, direction and parameters as the
snapshots report them, without echoing them back as requests.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, Final, cast, get_args

import annotated_types
import viser
from pydantic import ValidationError

from controller.device import HardLimits
from controller.fpvc import DEFAULT_PARAMS, PRESETS, Direction, FPVCParams
from controller.view.snapshot import (
    MAX_MANUAL_FORCE_N,
    MAX_PATIENT_STRENGTH_N,
    EStop,
    Mode,
    Pause,
    Resume,
    SetDirection,
    SetMode,
    SetParams,
    SimManualForce,
    SimPatientStrength,
    Stop,
    ViewRequest,
    ViewSetup,
    ViewSnapshot,
)

__all__ = ["ControlPanel", "SliderSpec", "param_slider_specs", "param_toggle_names"]

logger = logging.getLogger(__name__)

Submit = Callable[[ViewRequest], None]

_LABELS: Final[dict[str, str]] = {
    "f_i_n": "F_i (N)",
    "k_l_mm_per_n_s": "k_l (mm/(N·s))",
    "v_lm_mm_s": "V_lm (mm/s)",
    "k_n_per_s": "k_n (1/s)",
    "v_max_mm_s": "V_max (mm/s)",
    "end_approach_s": "CPM end approach (s)",
    "actuator_lag_s": "Feed-forward lead (s)",
    "feedforward": "Feed-forward",
    "feedforward_normal": "Feed-forward on V_n",
}
_CUSTOM: Final = "(custom)"
_MODES: Final[tuple[Mode, ...]] = get_args(Mode)
_DIRECTIONS: Final[tuple[Direction, ...]] = get_args(Direction)
_DEFAULT_STRENGTH_N: Final = 150.0
"""Strength slider start when the setup does not say (``PatientProfile``'s default, N)."""


@dataclass(frozen=True, slots=True)
class SliderSpec:
    """A parameter slider: the ``FPVCParams`` field, its label and its range (field units)."""

    name: str
    label: str
    min: float
    max: float
    step: float
    hint: str | None


def _nice_step(span: float) -> float:
    """A power of ten giving at least ~200 positions across a span."""
    return float(10.0 ** math.floor(math.log10(span / 200.0)))


def param_slider_specs(limits: HardLimits | None = None) -> tuple[SliderSpec, ...]:
    """Slider ranges of every numeric ``FPVCParams`` field, from its validation constraints.

    Args:
        limits: the device's hard limits; when given, the speed cap ``v_max_mm_s`` slider
            stops at ``max_pedal_speed_mm_s``.

    Returns:
        One spec per float field, in the model's field order.

    Raises:
        ValueError: a numeric field without both a lower and an upper bound (a slider needs
            both; the FPVC model must declare them).
    """
    specs = []
    for name, info in FPVCParams.model_fields.items():
        if info.annotation is not float:
            continue
        low = high = None
        low_open = high_open = False
        for constraint in info.metadata:
            if isinstance(constraint, annotated_types.Ge):
                low = float(cast(float, constraint.ge))
            elif isinstance(constraint, annotated_types.Gt):
                low, low_open = float(cast(float, constraint.gt)), True
            elif isinstance(constraint, annotated_types.Le):
                high = float(cast(float, constraint.le))
            elif isinstance(constraint, annotated_types.Lt):
                high, high_open = float(cast(float, constraint.lt)), True
        if low is None or high is None:
            raise ValueError(f"FPVCParams.{name} needs both bounds to become a slider")
        step = _nice_step(high - low)
        if name == "v_max_mm_s" and limits is not None:
            high, high_open = min(high, limits.max_pedal_speed_mm_s), False
        specs.append(
            SliderSpec(
                name=name,
                label=_LABELS.get(name, name),
                min=low + step if low_open else low,
                max=high - step if high_open else high,
                step=step,
                hint=info.description,
            )
        )
    return tuple(specs)


def param_toggle_names() -> tuple[str, ...]:
    """The boolean ``FPVCParams`` fields (checkboxes), in field order."""
    return tuple(name for name, info in FPVCParams.model_fields.items() if info.annotation is bool)


def _assign(handle: viser.GuiInputHandle[Any] | viser.GuiButtonHandle, value: object) -> None:
    """Set a control's value (its update callbacks run synchronously on this thread).

    viser declares ``value``'s setter apart from its getter, which mypy reads as a read-only
    property; this is the one place that assigns it.
    """
    setattr(handle, "value", value)  # noqa: B010


def _preset_name(params: FPVCParams) -> str:
    for name, preset in PRESETS.items():
        if preset == params:
            return name
    return _CUSTOM


class ControlPanel:
    """The GUI panel of the view.

    Args:
        server: the running viser server.
        setup: the robot (limits bound the sliders; ``simulated`` adds the patient controls).
        submit: thread-safe, non-blocking sink for requests (e.g. ``queue.SimpleQueue.put``).
        identify: the signed-in user of a viser client id (``by`` on every request it causes).
        params: the parameters shown before the first snapshot.
        mode: the mode shown before the first snapshot.
        direction: the direction shown before the first snapshot.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        setup: ViewSetup,
        submit: Submit,
        *,
        identify: Callable[[int], str | None] | None = None,
        params: FPVCParams = DEFAULT_PARAMS,
        mode: Mode = "motomed",
        direction: Direction = "ccw",
    ) -> None:
        self.server = server
        self.setup = setup
        self._submit = submit
        self._identify = identify
        # Updates made by sync() run their callbacks synchronously on the syncing thread; a
        # per-thread flag lets those callbacks send nothing while a browser's callbacks, on
        # viser's threads, still do.
        self._local = threading.local()
        self._shown_params = params
        self._shown_mode: Mode = mode
        self._shown_direction: Direction = direction
        gui = server.gui

        with gui.add_folder("Session", order=1):
            self.mode = gui.add_dropdown("Mode", _MODES, initial_value=mode)
            self.direction = gui.add_dropdown("Direction", _DIRECTIONS, initial_value=direction)
            self.pause_button = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE)
            self.resume_button = gui.add_button("Resume", icon=viser.Icon.PLAYER_PLAY)
            self.stop_button = gui.add_button("Stop", icon=viser.Icon.PLAYER_STOP)
            self.estop_button = gui.add_button(
                "EMERGENCY STOP", color="red", icon=viser.Icon.ALERT_OCTAGON
            )
        with gui.add_folder("FPVC parameters", order=2):
            self.preset = gui.add_dropdown(
                "Preset", (*PRESETS, _CUSTOM), initial_value=_preset_name(params)
            )
            self.sliders: dict[str, viser.GuiSliderHandle[float]] = {}
            for spec in param_slider_specs(setup.limits):
                value = float(getattr(params, spec.name))
                self.sliders[spec.name] = gui.add_slider(
                    spec.label,
                    min=min(spec.min, value),
                    max=max(spec.max, value),
                    step=spec.step,
                    initial_value=value,
                    hint=spec.hint,
                )
            self.toggles: dict[str, viser.GuiCheckboxHandle] = {}
            for name in param_toggle_names():
                self.toggles[name] = gui.add_checkbox(
                    _LABELS.get(name, name),
                    initial_value=bool(getattr(params, name)),
                    hint=FPVCParams.model_fields[name].description,
                )
            self.apply_button = gui.add_button("Apply parameters", icon=viser.Icon.CHECK)
            self.revert_button = gui.add_button("Revert", icon=viser.Icon.ARROW_BACK_UP)
        self.strength: viser.GuiSliderHandle[float] | None = None
        self.manual_force: viser.GuiSliderHandle[float] | None = None
        self.release_button: viser.GuiButtonHandle | None = None
        if setup.simulated:
            max_force = min(MAX_MANUAL_FORCE_N, setup.limits.max_mcf_n)
            strength = (
                _DEFAULT_STRENGTH_N
                if setup.patient_strength_n is None
                else setup.patient_strength_n
            )
            with gui.add_folder("Simulation", order=3):
                self.strength = gui.add_slider(
                    "Patient strength (N)",
                    min=0.0,
                    max=MAX_PATIENT_STRENGTH_N,
                    step=1.0,
                    initial_value=strength,
                    hint="The virtual patient's largest voluntary force.",
                )
                self.manual_force = gui.add_slider(
                    "Manual force (N)",
                    min=-max_force,
                    max=max_force,
                    step=1.0,
                    initial_value=0.0,
                    hint="Push (+) or pull (−) on the pedal along the sensor axis.",
                )
                self.release_button = gui.add_button("Release manual force")
        self.status = gui.add_markdown("", order=4)

        by = self._attributed
        self.mode.on_update(by(self._on_mode))
        self.direction.on_update(by(self._on_direction))
        self.preset.on_update(by(self._on_preset))
        self.apply_button.on_click(by(self._on_apply))
        self.revert_button.on_click(by(self._on_revert))
        self.pause_button.on_click(by(lambda _: self._send(Pause())))
        self.resume_button.on_click(by(lambda _: self._send(Resume())))
        self.stop_button.on_click(by(lambda _: self._send(Stop())))
        self.estop_button.on_click(by(lambda _: self._send(EStop())))
        for slider in self.sliders.values():
            slider.on_update(by(self._on_edit))
        for box in self.toggles.values():
            box.on_update(by(self._on_edit))
        if self.strength is not None:
            self.strength.on_update(by(self._on_strength))
        if self.manual_force is not None:
            self.manual_force.on_update(by(self._on_manual_force))
        if self.release_button is not None:
            self.release_button.on_click(by(self._on_release))

    # -- callbacks (viser's threads) -----------------------------------------------------------

    def _from_sync(self) -> bool:
        return bool(getattr(self._local, "quiet", False))

    @contextlib.contextmanager
    def _quiet(self) -> Iterator[None]:
        """Within: control updates made on this thread send no request (nesting allowed)."""
        previous = self._from_sync()
        self._local.quiet = True
        try:
            yield
        finally:
            self._local.quiet = previous

    def _attributed(self, callback: Callable[[Any], None]) -> Callable[[Any], None]:
        """``callback`` with the viser client that caused the event remembered on this thread,
        so that :meth:`_send` can name its user."""

        def run(event: Any) -> None:
            previous = getattr(self._local, "client_id", None)
            self._local.client_id = getattr(event, "client_id", None)
            try:
                callback(event)
            finally:
                self._local.client_id = previous

        return run

    def _send(self, request: ViewRequest) -> None:
        client_id = getattr(self._local, "client_id", None)
        if self._identify is not None and client_id is not None:
            request = request.model_copy(update={"by": self._identify(int(client_id))})
        try:
            self._submit(request)
        except Exception:
            logger.exception("could not queue the view request %s", request.kind)
            self.status.content = f"could not send {request.kind}"
            return
        self.status.content = f"sent: {request.kind.replace('_', ' ')}"

    def _on_mode(self, _: Any) -> None:
        if self._from_sync():
            return
        self._request(lambda: SetMode(mode=self.mode.value))

    def _on_direction(self, _: Any) -> None:
        if self._from_sync():
            return
        self._request(lambda: SetDirection(direction=self.direction.value))

    def _request(self, build: Callable[[], ViewRequest]) -> None:
        # A browser can send any value for a control; the request model is the judge.
        try:
            request = build()
        except ValidationError as exc:
            problem = "; ".join(
                f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors()
            )
            logger.warning("view request refused: %s", problem)
            self.status.content = f"not sent — {problem}"
            return
        self._send(request)

    def _on_preset(self, _: Any) -> None:
        if self._from_sync() or self.preset.value == _CUSTOM:
            return
        self._show_params(PRESETS[self.preset.value])

    def _on_edit(self, _: Any) -> None:
        # Name the preset the edited values equal, if any (nothing is sent before Apply).
        try:
            name = _preset_name(self.edited_params())
        except ValidationError:
            name = _CUSTOM
        if name != self.preset.value:
            with self._quiet():
                _assign(self.preset, name)

    def edited_params(self) -> FPVCParams:
        """The parameters as the controls show them.

        Raises:
            pydantic.ValidationError: a combination the FPVC model refuses.
        """
        values: dict[str, float | bool] = {
            name: float(slider.value) for name, slider in self.sliders.items()
        }
        values.update({name: bool(box.value) for name, box in self.toggles.items()})
        return FPVCParams(**values)

    def _on_apply(self, _: Any) -> None:
        self._request(lambda: SetParams(params=self.edited_params()))

    def _on_revert(self, _: Any) -> None:
        self._show_params(self._shown_params)
        self.status.content = "parameters reverted to the controller's"

    def _on_strength(self, _: Any) -> None:
        strength = self.strength
        if self._from_sync() or strength is None:
            return
        self._request(lambda: SimPatientStrength(strength_n=float(strength.value)))

    def _on_manual_force(self, _: Any) -> None:
        force = self.manual_force
        if self._from_sync() or force is None:
            return
        self._request(lambda: SimManualForce(force_n=float(force.value)))

    def _on_release(self, _: Any) -> None:
        force = self.manual_force
        if force is None:
            return
        if force.value != 0.0:
            _assign(force, 0.0)  # its update callback sends the zero force
        else:
            self._send(SimManualForce(force_n=0.0))

    # -- from the controller (the view's main thread) ------------------------------------------

    def _show_params(self, params: FPVCParams) -> None:
        for name, slider in self.sliders.items():
            value = float(getattr(params, name))
            # The controller accepted it, so widen the slider rather than misreport the value.
            slider.min = min(slider.min, value)
            slider.max = max(slider.max, value)
            _assign(slider, value)
        for name, box in self.toggles.items():
            _assign(box, bool(getattr(params, name)))
        _assign(self.preset, _preset_name(params))

    def sync(self, snapshot: ViewSnapshot) -> None:
        """Show the mode, direction and parameters the controller reports, when they change.

        A parameter change the controller reports overwrites unapplied edits: the panel shows
        what is in force.
        """
        with self._quiet():
            if snapshot.mode != self._shown_mode:
                _assign(self.mode, snapshot.mode)
                self._shown_mode = snapshot.mode
            if snapshot.direction != self._shown_direction:
                _assign(self.direction, snapshot.direction)
                self._shown_direction = snapshot.direction
            if snapshot.params != self._shown_params:
                self._show_params(snapshot.params)
                self._shown_params = snapshot.params
