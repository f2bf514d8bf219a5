"""The GUI panel: bounded controls whose callbacks only enqueue typed requests."""

from __future__ import annotations

import dataclasses
import queue
from collections.abc import Iterator
from typing import Any

import pytest
import viser

from controller.device import load_default_device
from controller.fpvc import DEFAULT_PARAMS, PAPER_LITERAL_PARAMS, FPVCParams
from controller.trajectory import DEFAULT_CIRCLE
from controller.view.gui import ControlPanel, param_slider_specs, param_toggle_names
from controller.view.scene import make_server
from controller.view.snapshot import (
    EStop,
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

DEVICE = load_default_device()
SETUP = ViewSetup.from_device(DEVICE, patient_strength_n=120.0)


@pytest.fixture(scope="module")
def server() -> Iterator[viser.ViserServer]:
    srv = make_server("127.0.0.1", 0)
    yield srv
    srv.stop()


@pytest.fixture
def requests() -> queue.SimpleQueue[ViewRequest]:
    return queue.SimpleQueue()


@pytest.fixture
def panel(server: viser.ViserServer, requests: queue.SimpleQueue[ViewRequest]) -> ControlPanel:
    server.gui.reset()
    return ControlPanel(server, SETUP, requests.put)


def drain(requests: queue.SimpleQueue[ViewRequest]) -> list[ViewRequest]:
    out = []
    while not requests.empty():
        out.append(requests.get_nowait())
    return out


def press(button: viser.GuiButtonHandle) -> None:
    # What viser does when a browser clicks: the value is set and the callbacks run.
    button.value = True


def set_value(handle: Any, value: object) -> None:
    handle.value = value


def test_a_request_names_the_signed_in_user_of_the_client_that_caused_it(
    server: viser.ViserServer, requests: queue.SimpleQueue[ViewRequest]
) -> None:
    server.gui.reset()
    users = {7: "alice"}
    panel = ControlPanel(server, SETUP, requests.put, identify=users.get)
    # What viser does when client 7 clicks: each registered callback gets a GuiEvent.
    for callback in panel.pause_button._impl.update_cb:
        callback(viser.GuiEvent(client=None, client_id=7, target=panel.pause_button))
    for callback in panel.stop_button._impl.update_cb:
        callback(viser.GuiEvent(client=None, client_id=8, target=panel.stop_button))
    assert drain(requests) == [Pause(by="alice"), Stop(by=None)]
    press(panel.estop_button)  # not from any browser: no client, no user
    assert drain(requests) == [EStop()]


def test_sliders_carry_the_fpvc_field_bounds(panel: ControlPanel) -> None:
    assert set(panel.sliders) == {
        "f_i_n",
        "k_l_mm_per_n_s",
        "v_lm_mm_s",
        "k_n_per_s",
        "v_max_mm_s",
        "end_approach_s",
        "actuator_lag_s",
    }
    f_i = panel.sliders["f_i_n"]
    assert (f_i.min, f_i.max) == (0.0, 100.0)  # ge 0, le 100
    k_l = panel.sliders["k_l_mm_per_n_s"]
    assert k_l.min == pytest.approx(k_l.step)  # gt 0: one step in
    assert k_l.min > 0.0
    assert k_l.max == 50.0
    assert panel.sliders["k_n_per_s"].max == 10.0
    # The speed cap stops at the device's pedal-speed limit (160 < the model's 300).
    assert panel.sliders["v_max_mm_s"].max == DEVICE.limits.max_pedal_speed_mm_s
    for spec in param_slider_specs():
        field = FPVCParams.model_fields[spec.name]
        assert spec.min <= float(getattr(DEFAULT_PARAMS, spec.name)) <= spec.max
        # Every slider end is a value the model accepts.
        FPVCParams(**{spec.name: spec.min})
        FPVCParams(**{spec.name: spec.max})
        assert spec.hint == field.description
    assert set(panel.toggles) == set(param_toggle_names()) == {"feedforward", "feedforward_normal"}


def test_buttons_enqueue_their_requests(
    panel: ControlPanel, requests: queue.SimpleQueue[ViewRequest]
) -> None:
    press(panel.pause_button)
    press(panel.resume_button)
    press(panel.stop_button)
    press(panel.estop_button)
    assert drain(requests) == [Pause(), Resume(), Stop(), EStop()]
    assert "estop" in panel.status.content


def test_mode_and_direction_are_sent_at_once(
    panel: ControlPanel, requests: queue.SimpleQueue[ViewRequest]
) -> None:
    set_value(panel.mode, "cpm")
    set_value(panel.direction, "cw")
    assert drain(requests) == [SetMode(mode="cpm"), SetDirection(direction="cw")]


def test_parameters_are_sent_only_by_apply(
    panel: ControlPanel, requests: queue.SimpleQueue[ViewRequest]
) -> None:
    set_value(panel.sliders["f_i_n"], 15.0)
    set_value(panel.sliders["k_l_mm_per_n_s"], 5.0)
    set_value(panel.toggles["feedforward"], True)
    assert drain(requests) == []
    assert panel.preset.value == "(custom)"
    press(panel.apply_button)
    sent = drain(requests)
    assert sent == [
        SetParams(
            params=DEFAULT_PARAMS.model_copy(
                update={"f_i_n": 15.0, "k_l_mm_per_n_s": 5.0, "feedforward": True}
            )
        )
    ]


def test_a_refused_value_is_reported_not_sent(
    panel: ControlPanel, requests: queue.SimpleQueue[ViewRequest]
) -> None:
    # A browser can send a value beyond the slider; the request model refuses it.
    set_value(panel.sliders["k_n_per_s"], 50.0)
    press(panel.apply_button)
    assert drain(requests) == []
    assert "k_n_per_s" in panel.status.content


def test_a_preset_loads_the_controls_without_sending(
    panel: ControlPanel, requests: queue.SimpleQueue[ViewRequest]
) -> None:
    set_value(panel.preset, "paper-literal")
    assert drain(requests) == []
    assert panel.edited_params() == PAPER_LITERAL_PARAMS
    assert panel.sliders["k_l_mm_per_n_s"].value == 0.75
    press(panel.apply_button)
    assert drain(requests) == [SetParams(params=PAPER_LITERAL_PARAMS)]
    press(panel.revert_button)
    assert panel.edited_params() == DEFAULT_PARAMS
    assert panel.preset.value == "default"
    assert drain(requests) == []


def _snapshot(**changes: object) -> ViewSnapshot:
    base = ViewSnapshot(
        tick=1,
        t_s=0.0,
        state="running",
        phase="active",
        mode="motomed",
        direction="ccw",
        lengths_mm=(431.0, 431.4, 500.0),
        pedal_mm=(0.0, -670.0, 570.0),
        mcf_raw_n=0.0,
        mcf_filtered_n=0.0,
        error_mm=0.0,
        speed_mm_s=0.0,
        v_t_mm_s=0.0,
        path_phase=0.25,
        cycles=0,
        flags=0,
        trajectory=DEFAULT_CIRCLE,
        params=DEFAULT_PARAMS,
    )
    return dataclasses.replace(base, **changes)  # type: ignore[arg-type]


def test_sync_shows_the_controller_without_echoing(
    panel: ControlPanel, requests: queue.SimpleQueue[ViewRequest]
) -> None:
    params = FPVCParams(f_i_n=20.0, v_max_mm_s=120.0, feedforward=True)
    panel.sync(_snapshot(mode="cpm", direction="cw", params=params))
    assert drain(requests) == []
    assert panel.mode.value == "cpm"
    assert panel.direction.value == "cw"
    assert panel.edited_params() == params
    assert panel.preset.value == "(custom)"
    # The user's own changes still go out after a sync.
    set_value(panel.mode, "motomed")
    assert drain(requests) == [SetMode(mode="motomed")]


def test_sync_widens_a_slider_for_an_accepted_value(
    panel: ControlPanel, requests: queue.SimpleQueue[ViewRequest]
) -> None:
    params = FPVCParams(v_max_mm_s=200.0)  # above this device's slider end
    panel.sync(_snapshot(params=params))
    assert panel.sliders["v_max_mm_s"].value == 200.0
    assert panel.sliders["v_max_mm_s"].max == 200.0
    assert drain(requests) == []


def test_simulation_controls(panel: ControlPanel, requests: queue.SimpleQueue[ViewRequest]) -> None:
    assert panel.strength is not None
    assert panel.manual_force is not None
    assert panel.release_button is not None
    assert panel.strength.value == 120.0
    assert panel.manual_force.max == min(300.0, DEVICE.limits.max_mcf_n)
    assert panel.manual_force.min == -panel.manual_force.max
    set_value(panel.strength, 90.0)
    set_value(panel.manual_force, -35.0)
    press(panel.release_button)
    press(panel.release_button)
    assert drain(requests) == [
        SimPatientStrength(strength_n=90.0),
        SimManualForce(force_n=-35.0),
        SimManualForce(force_n=0.0),
        SimManualForce(force_n=0.0),
    ]
    assert panel.manual_force.value == 0.0


def test_a_real_robot_has_no_simulation_controls(
    server: viser.ViserServer, requests: queue.SimpleQueue[ViewRequest]
) -> None:
    server.gui.reset()
    panel = ControlPanel(server, dataclasses.replace(SETUP, simulated=False), requests.put)
    assert panel.strength is None
    assert panel.manual_force is None
    assert panel.release_button is None


def test_a_failing_sink_is_reported(server: viser.ViserServer) -> None:
    server.gui.reset()

    def broken(_: ViewRequest) -> None:
        raise queue.Full

    panel = ControlPanel(server, SETUP, broken)
    press(panel.estop_button)
    assert "could not send estop" in panel.status.content


def test_quiet_sync_is_per_thread(
    panel: ControlPanel, requests: queue.SimpleQueue[ViewRequest]
) -> None:
    import threading

    # While the view's main thread syncs, a browser's update on another thread still counts.
    with panel._quiet():
        worker = threading.Thread(target=set_value, args=(panel.direction, "cw"))
        worker.start()
        worker.join()
        set_value(panel.mode, "cpm")
    assert drain(requests) == [SetDirection(direction="cw")]
