"""The scene draws snapshots into a real (in-process) viser server."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from collections.abc import Iterator
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
import viser
import viser.transforms as vtf

from controller.device import load_default_device
from controller.fpvc import DEFAULT_PARAMS
from controller.kinematics import Vec3, forward, inverse, joint_angles
from controller.trajectory import DEFAULT_CIRCLE, DEFAULT_LINE
from controller.view.linkage import actuator_mounts, linkage_points
from controller.view.scene import (
    M_PER_MM,
    RobotScene,
    _trail_colors,
    check_loopback,
    error_color,
    make_server,
    quat_from_z,
)
from controller.view.snapshot import ViewSetup, ViewSnapshot

DEVICE = load_default_device()
GEOMETRY = DEVICE.geometry
HIP = (0.0, -1350.0, 500.0)


@pytest.fixture(scope="module")
def server() -> Iterator[viser.ViserServer]:
    srv = make_server("127.0.0.1", 0)
    yield srv
    srv.stop()


@pytest.fixture
def scene(server: viser.ViserServer) -> Iterator[RobotScene]:
    robot = RobotScene(
        server,
        ViewSetup.from_device(DEVICE, hip_mm=HIP),
        trail_period_s=0.0,
        readout_period_s=0.0,
    )
    yield robot
    robot.remove()


def snapshot_at(point: Vec3, **changes: object) -> ViewSnapshot:
    lengths = inverse(point, GEOMETRY)
    base = ViewSnapshot(
        tick=1,
        t_s=0.002,
        state="running",
        phase="active",
        mode="motomed",
        direction="ccw",
        lengths_mm=lengths,
        pedal_mm=forward(lengths, GEOMETRY),
        mcf_raw_n=30.0,
        mcf_filtered_n=28.0,
        error_mm=DEFAULT_CIRCLE.signed_error(point),
        speed_mm_s=83.8,
        v_t_mm_s=80.0,
        path_phase=DEFAULT_CIRCLE.phase(point),
        cycles=4,
        flags=0,
        trajectory=DEFAULT_CIRCLE,
        params=DEFAULT_PARAMS,
    )
    return dataclasses.replace(base, **changes)  # type: ignore[arg-type]


def world_of_shank_point(
    scene: RobotScene, local_m: npt.NDArray[np.float64]
) -> npt.NDArray[np.float64]:
    thigh = vtf.SE3.from_rotation_and_translation(
        vtf.SO3(np.asarray(scene.thigh.wxyz)), np.asarray(scene.thigh.position)
    )
    shank = vtf.SE3.from_rotation_and_translation(
        vtf.SO3(np.asarray(scene.shank.wxyz)), np.asarray(scene.shank.position)
    )
    return np.asarray((thigh @ shank).apply(local_m))


def world_of_thigh_point(
    scene: RobotScene, local_m: npt.NDArray[np.float64]
) -> npt.NDArray[np.float64]:
    thigh = vtf.SE3.from_rotation_and_translation(
        vtf.SO3(np.asarray(scene.thigh.wxyz)), np.asarray(scene.thigh.position)
    )
    return np.asarray(thigh.apply(local_m))


def _pose(handle: viser.SceneNodeHandle) -> vtf.SE3:
    return vtf.SE3.from_rotation_and_translation(
        vtf.SO3(np.asarray(handle.wxyz)), np.asarray(handle.position)
    )


def cylinder_ends(
    scene: RobotScene, actuator: Any, handle: viser.CylinderHandle
) -> tuple[npt.NDArray[np.float64], ...]:
    """World ends of an actuator's body or rod (through the actuator's and the thigh's frame)."""
    world = _pose(actuator.frame) @ _pose(handle)
    if actuator.in_thigh:
        world = _pose(scene.thigh) @ world
    half = 0.5 * handle.height
    return (
        np.asarray(world.apply(np.array([0.0, 0.0, -half]))),
        np.asarray(world.apply(np.array([0.0, 0.0, half]))),
    )


START = (0.0, -670.0, 620.0)
TOP = (0.0, -670.0, 570.0)
FRONT = (0.0, -770.0, 470.0)
# Out of the sagittal plane (β ≠ 0), where a wrong rotation order would show.
SIDE = (60.0, -700.0, 500.0)
OTHER_SIDE = (-50.0, -640.0, 560.0)


def test_the_pedal_follows_the_snapshot(scene: RobotScene) -> None:
    pedal_local = np.asarray(scene.pedal.position)
    scene.draw(snapshot_at(TOP))
    first_wxyz = np.array(scene.thigh.wxyz)
    assert world_of_shank_point(scene, pedal_local) == pytest.approx(
        np.array(TOP) * M_PER_MM, abs=1e-9
    )
    scene.draw(snapshot_at(FRONT, tick=2))
    assert not np.allclose(scene.thigh.wxyz, first_wxyz)
    assert world_of_shank_point(scene, pedal_local) == pytest.approx(
        np.array(FRONT) * M_PER_MM, abs=1e-9
    )
    assert scene.points is not None
    assert scene.points.f == pytest.approx(FRONT, abs=1e-6)
    assert scene.pose_problem is None
    for point in (SIDE, OTHER_SIDE):
        scene.draw(snapshot_at(point, tick=3))
        assert world_of_shank_point(scene, pedal_local) == pytest.approx(
            np.array(point) * M_PER_MM, abs=1e-9
        )


def test_actuators_span_their_mount_points(scene: RobotScene) -> None:
    for point in (TOP, FRONT, START, SIDE, OTHER_SIDE):
        scene.draw(snapshot_at(point))
        mounts = actuator_mounts(linkage_points(joint_angles(point, GEOMETRY), GEOMETRY))
        for actuator, (base_end, rod_end) in zip(scene.actuators, mounts, strict=True):
            body_start, _ = cylinder_ends(scene, actuator, actuator.body)
            _, rod_tip = cylinder_ends(scene, actuator, actuator.rod)
            assert body_start == pytest.approx(np.array(base_end) * M_PER_MM, abs=1e-6)
            assert rod_tip == pytest.approx(np.array(rod_end) * M_PER_MM, abs=1e-6)


def test_drawn_pins_are_the_actuator_mounts(scene: RobotScene) -> None:
    # The actuators (drawn in world coordinates) end on the pins carried by the thigh and shank
    # frames, so the two halves of the drawing agree.
    for point in (TOP, SIDE, OTHER_SIDE):
        scene.draw(snapshot_at(point))
        links = linkage_points(joint_angles(point, GEOMETRY), GEOMETRY)
        for name in ("a1", "a2"):
            assert np.asarray(scene.pins[name].position) == pytest.approx(
                np.array(getattr(links, name)) * M_PER_MM, abs=1e-9
            )
        for name in ("b1", "b2", "c3"):
            local = np.asarray(scene.pins[name].position)
            assert world_of_thigh_point(scene, local) == pytest.approx(
                np.array(getattr(links, name)) * M_PER_MM, abs=1e-9
            )
        local = np.asarray(scene.pins["c2"].position)
        assert world_of_shank_point(scene, local) == pytest.approx(
            np.array(links.c2) * M_PER_MM, abs=1e-9
        )


def test_a_rod_lengthens_with_its_actuator(scene: RobotScene) -> None:
    scene.draw(snapshot_at(TOP))
    rods_top = [actuator.rod.height for actuator in scene.actuators]
    scene.draw(snapshot_at(FRONT))
    rods_front = [actuator.rod.height for actuator in scene.actuators]
    lengths_top = inverse(TOP, GEOMETRY)
    lengths_front = inverse(FRONT, GEOMETRY)
    for k in (0, 2):
        assert rods_front[k] - rods_top[k] == pytest.approx(
            (lengths_front[k] - lengths_top[k]) * M_PER_MM, abs=1e-9
        )


def test_reference_circle_is_drawn_at_its_radius(scene: RobotScene) -> None:
    scene.draw(snapshot_at(TOP))
    points = np.asarray(scene.reference.points, dtype=np.float64).reshape(-1, 3)
    centre = np.array(DEFAULT_CIRCLE.center) * M_PER_MM
    radii = np.linalg.norm(points - centre, axis=1)
    assert radii == pytest.approx(DEFAULT_CIRCLE.radius_mm * M_PER_MM, abs=1e-6)
    assert scene.reference.visible


def test_reference_line_and_a_new_path_clears_the_trail(scene: RobotScene) -> None:
    scene.draw(snapshot_at(TOP, tick=1))
    scene.draw(snapshot_at(FRONT, tick=2))
    assert scene.trail.visible
    start = (0.0, -725.0, 400.0)
    scene.draw(snapshot_at(start, tick=3, trajectory=DEFAULT_LINE, mode="cpm"))
    ends = np.asarray(scene.reference.points, dtype=np.float64).reshape(-1, 3)
    assert ends == pytest.approx(np.array(DEFAULT_LINE.sample(2)) * M_PER_MM, abs=1e-6)
    assert not scene.trail.visible  # one vertex since the path changed


def test_trail_grows_and_is_coloured_by_error(scene: RobotScene) -> None:
    errors = []
    for k in range(12):
        angle = 0.2 * k
        radius = 100.0 + 2.5 * k
        point = (0.0, -670.0 + radius * math.cos(angle), 470.0 + radius * math.sin(angle))
        snapshot = snapshot_at(point, tick=k + 1, error_mm=radius - 100.0)
        errors.append(radius - 100.0)
        scene.draw(snapshot, now_s=float(k))
    segments = np.asarray(scene.trail.points)
    colours = np.asarray(scene.trail.colors)
    assert segments.shape == (11, 2, 3)
    assert colours.shape == (11, 2, 3)
    assert tuple(colours[0, 0]) == error_color(errors[0], scene.error_scale_mm)
    assert tuple(colours[-1, 1]) == error_color(errors[-1], scene.error_scale_mm)
    assert tuple(colours[0, 0]) != tuple(colours[-1, 1])


def test_trail_restarts_when_ticks_go_back(scene: RobotScene) -> None:
    scene.draw(snapshot_at(TOP, tick=10))
    scene.draw(snapshot_at(FRONT, tick=11))
    assert np.asarray(scene.trail.points).shape[0] == 1
    scene.draw(snapshot_at(START, tick=1))
    assert not scene.trail.visible


def test_trail_updates_are_rate_limited(server: viser.ViserServer) -> None:
    robot = RobotScene(server, ViewSetup.from_device(DEVICE), trail_period_s=1.0)
    try:
        robot.draw(snapshot_at(TOP, tick=1), now_s=0.0)
        robot.draw(snapshot_at(FRONT, tick=2), now_s=0.1)
        assert not robot.trail.visible  # the second vertex waits for the period
        robot.draw(snapshot_at(FRONT, tick=3), now_s=1.1)
        assert np.asarray(robot.trail.points).shape[0] == 1
    finally:
        robot.remove()


def test_mcf_arrow_points_along_the_leg_axis(scene: RobotScene) -> None:
    scene.draw(snapshot_at(TOP, mcf_filtered_n=50.0))
    assert scene.mcf_arrow.visible
    tail, tip = np.asarray(scene.mcf_arrow.points, dtype=np.float64)[0]
    hip = np.array(HIP) * M_PER_MM
    assert tail == pytest.approx(np.array(TOP) * M_PER_MM, abs=1e-6)
    assert np.linalg.norm(tip - tail) == pytest.approx(50.0 * scene.mcf_mm_per_n * M_PER_MM)
    assert np.linalg.norm(tip - hip) > np.linalg.norm(tail - hip)  # a push points away
    scene.draw(snapshot_at(TOP, mcf_filtered_n=-20.0))
    tail, tip = np.asarray(scene.mcf_arrow.points, dtype=np.float64)[0]
    assert np.linalg.norm(tip - hip) < np.linalg.norm(tail - hip)
    scene.draw(snapshot_at(TOP, mcf_filtered_n=0.1))
    assert not scene.mcf_arrow.visible
    scene.draw(snapshot_at(TOP, mcf_filtered_n=math.nan))
    assert not scene.mcf_arrow.visible


def test_mcf_arrow_without_a_hip_follows_the_link_df(server: viser.ViserServer) -> None:
    robot = RobotScene(server, ViewSetup.from_device(DEVICE))
    try:
        robot.draw(snapshot_at(FRONT, mcf_filtered_n=40.0))
        tail, tip = np.asarray(robot.mcf_arrow.points, dtype=np.float64)[0]
        assert robot.points is not None
        df = np.array(robot.points.f) - np.array(robot.points.d)
        direction = (tip - tail) / np.linalg.norm(tip - tail)
        assert direction == pytest.approx(df / np.linalg.norm(df), abs=1e-6)
    finally:
        robot.remove()


def test_readout_shows_the_numbers(scene: RobotScene) -> None:
    scene.draw(snapshot_at(TOP, error_mm=-2.345, cycles=9, speed_mm_s=81.6))
    assert "-2.3 mm" in scene.readout.content
    assert "cycles **9**" in scene.readout.content
    assert "82 mm/s" in scene.readout.content
    assert "running" in scene.readout.content
    assert scene.label.text == "e -2.3 mm · v 82 mm/s"
    scene.draw(snapshot_at(TOP, error_mm=math.nan))
    assert "error **—**" in scene.readout.content


def test_readout_numbers_are_rate_limited(server: viser.ViserServer) -> None:
    robot = RobotScene(server, ViewSetup.from_device(DEVICE), readout_period_s=0.5)
    try:
        robot.draw(snapshot_at(TOP, error_mm=1.0), now_s=10.0)
        robot.draw(snapshot_at(TOP, error_mm=7.0), now_s=10.1)
        assert "+1.0 mm" in robot.readout.content  # numbers wait for the period
        robot.draw(snapshot_at(TOP, error_mm=7.0, state="paused"), now_s=10.2)
        assert "paused" in robot.readout.content  # a state change shows at once
        assert "+7.0 mm" in robot.readout.content
        robot.draw(snapshot_at(TOP, error_mm=3.0, state="paused"), now_s=10.8)
        assert "+3.0 mm" in robot.readout.content
    finally:
        robot.remove()


def test_unreachable_lengths_keep_the_last_pose(scene: RobotScene) -> None:
    scene.draw(snapshot_at(TOP))
    wxyz = np.array(scene.thigh.wxyz)
    scene.draw(snapshot_at(TOP, lengths_mm=(900.0, 431.4, 450.0)))
    assert scene.pose_problem is not None
    assert "actuator 1" in scene.pose_problem
    assert "pose not drawn" in scene.readout.content
    assert np.array(scene.thigh.wxyz) == pytest.approx(wxyz)
    scene.draw(snapshot_at(TOP, lengths_mm=(math.nan, 431.4, 450.0)))
    assert scene.pose_problem is not None
    scene.draw(snapshot_at(FRONT))
    assert scene.pose_problem is None


def test_rod_turns_orange_near_its_stroke_end(scene: RobotScene) -> None:
    scene.draw(snapshot_at(TOP))
    assert not any(actuator.near_end for actuator in scene.actuators)
    lengths = list(inverse(TOP, GEOMETRY))
    lengths[2] = GEOMETRY.stroke_max_mm - 5.0
    scene.draw(snapshot_at(TOP, lengths_mm=tuple(lengths)))
    assert scene.actuators[2].near_end
    assert tuple(scene.actuators[2].rod.color) != tuple(scene.actuators[0].rod.color)


def test_error_color_ramp() -> None:
    assert error_color(0.0, 20.0) == (40, 180, 40)
    assert error_color(-10.0, 20.0) == (240, 180, 40)
    assert error_color(20.0, 20.0) == (240, 40, 40)
    assert error_color(500.0, 20.0) == (240, 40, 40)
    assert error_color(math.nan, 20.0) == (128, 128, 128)
    errors = np.array([0.0, 3.0, -7.5, 10.0, 14.2, -20.0, 99.0, math.nan])
    colours = _trail_colors(errors, 20.0)
    for k, e in enumerate(errors):
        row = colours[k, 0] if k < len(errors) - 1 else colours[k - 1, 1]
        assert tuple(int(c) for c in row) == error_color(float(e), 20.0)


@pytest.mark.parametrize(
    "direction", [(0.0, 0.0, 1.0), (0.0, 0.0, -1.0), (1.0, 2.0, -0.5), (0.0, -3.0, 0.1)]
)
def test_quat_from_z_turns_z_onto_the_direction(direction: Vec3) -> None:
    q = np.array(quat_from_z(direction))
    assert np.linalg.norm(q) == pytest.approx(1.0)
    z = vtf.SO3(q).apply(np.array([0.0, 0.0, 1.0]))
    assert z == pytest.approx(np.array(direction) / np.linalg.norm(direction), abs=1e-12)


def test_only_loopback_hosts_are_accepted() -> None:
    for host in ("127.0.0.1", "127.0.0.2", "::1", "localhost"):
        assert check_loopback(host) == host
    for host in ("0.0.0.0", "192.168.1.5", "example.org", "::"):
        with pytest.raises(ValueError, match="loopback"):
            check_loopback(host)
    with pytest.raises(ValueError, match="port"):
        make_server("127.0.0.1", 70000)


def test_share_url_is_refused(server: viser.ViserServer) -> None:
    assert server.request_share_url() is None


def test_scene_and_view_process_do_not_import_each_other() -> None:
    # Each is imported alone in a fresh interpreter: neither may pull in the other.
    for module, other in (
        ("controller.view.scene", "controller.view.process"),
        ("controller.view.process", "controller.view.scene"),
    ):
        code = f"import sys, {module}; sys.exit({other!r} in sys.modules)"
        result = subprocess.run([sys.executable, "-c", code], check=False, timeout=60)
        assert result.returncode == 0, f"{module} imports {other}"
