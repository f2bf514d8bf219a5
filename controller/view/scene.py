"""Draws snapshots of the robot into a viser server (a read-only subscriber; STYLE.md item 10).

The scene is a small kinematic tree in viser's units, metres (the controller's millimetres
divided by 1000), {O-XYZ} of DESIGN.md §5 with +Z up:

- ``/robot/base``: the base plate, the fixed members OA₁ and OA₂, the universal joint O.
- ``/robot/thigh``: a frame at O turned by R = R_y(β)·R_x(α), holding the rod OD, the brackets
  BB₁, BB₂ and CC₃ and their pins; ``/robot/thigh/shank``: a frame at D turned by R_x(γ) about
  the knee axis, holding the link DF, the bracket C₁C₂ and the pedal at F.
- the three actuators between their mount points (``linkage``): each a frame at its base pin
  turned so that +Z points at its rod pin, holding a fixed-length body and a rod that
  lengthens and shortens with the measured length (``/robot/actuators/1`` and ``2`` stand on
  the base, ``/robot/thigh/actuator_3`` on OD); a rod turns orange within 10 mm of the
  command limiter's stroke margin.
- ``/mcf``: an arrow at the pedal along the leg axis (hip → pedal when the setup knows the
  hip, else D → F), pointing away from the hip for a push, length proportional to the filtered
  MCF.
- ``/reference``: the reference trajectory; ``/trail``: the recent actual path, each vertex
  coloured by its |signed error| (green at 0, yellow at half ``error_scale_mm``, red beyond).
- a 3-D label at the pedal and a GUI readout with state, error, speed, MCF and cycles.

``RobotScene.draw`` reads a snapshot and writes node properties inside ``server.atomic()``, so
that a browser applies each picture at once. It never raises for a snapshot's content: lengths
the kinematics refuses keep the last pose and say why in the readout; non-finite numbers are
shown as missing.
"""

from __future__ import annotations

import collections
import logging
import math
import time
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt
import viser

from controller.kinematics import JointAngles, KinematicsError, Vec3, angles_from_lengths
from controller.view.linkage import LinkagePoints, actuator_mounts, linkage_points
from controller.view.loopback import check_loopback
from controller.view.snapshot import ViewSetup, ViewSnapshot

__all__ = [
    "M_PER_MM",
    "RobotScene",
    "check_loopback",
    "error_color",
    "make_server",
    "quat_from_z",
]

logger = logging.getLogger(__name__)

M_PER_MM: Final = 1e-3
"""viser's scene unit is the metre; the controller's is the millimetre."""

Wxyz = tuple[float, float, float, float]
Rgb = tuple[int, int, int]

_STEEL: Final[Rgb] = (150, 155, 165)
_LINK: Final[Rgb] = (70, 110, 170)
_JOINT: Final[Rgb] = (230, 190, 60)
_BODY: Final[Rgb] = (60, 60, 70)
_ROD: Final[Rgb] = (200, 200, 205)
_ROD_NEAR_END: Final[Rgb] = (240, 140, 30)
_PEDAL: Final[Rgb] = (40, 40, 40)
_PUSH: Final[Rgb] = (30, 120, 230)
_PULL: Final[Rgb] = (230, 110, 30)
_REFERENCE: Final[Rgb] = (120, 120, 120)

_STROKE_WARNING_MM: Final = 10.0
_MIN_ARROW_N: Final = 0.5


class _NoShareViserServer(viser.ViserServer):
    """A viser server whose share-URL tunnel can never open: the view has no authentication
    and must be reachable only through the backend's authenticated proxy (DESIGN.md §1)."""

    def request_share_url(self, verbose: bool = True) -> str | None:
        logger.warning("refused a share-URL request: the view is served on localhost only")
        return None


def make_server(
    host: str = "127.0.0.1", port: int = 8080, *, label: str = "HE-LRR"
) -> viser.ViserServer:
    """Start a viser server for the view: loopback only, share URL disabled, +Z up.

    Args:
        host: loopback bind address.
        port: TCP port; 0 lets the OS choose. viser moves on to the next free port when the
            one asked for is taken, so read the bound one with ``server.get_port()``.
        label: the GUI panel's title.

    Returns:
        The running server (stop it with ``server.stop()``).

    Raises:
        ValueError: a non-loopback host or a port outside 0–65535.
    """
    check_loopback(host)
    if not 0 <= port <= 65535:
        raise ValueError(f"port must be within 0–65535, got {port}")
    server = _NoShareViserServer(host=host, port=port, label=label, verbose=False)
    server.gui.configure_theme(show_share_button=False, show_logo=False)
    server.scene.set_up_direction("+z")
    return server


def error_color(error_mm: float, scale_mm: float) -> Rgb:
    """Colour of a trail vertex for a signed trajectory error.

    Args:
        error_mm: signed error, mm (only its magnitude matters).
        scale_mm: the |error| drawn fully red, mm (> 0).

    Returns:
        RGB 0–255: green at 0, yellow at scale/2, red at and beyond scale; grey if not finite.
    """
    if not math.isfinite(error_mm):
        return (128, 128, 128)
    t = min(abs(error_mm) / scale_mm, 1.0)
    if t <= 0.5:
        return (round(40 + 400 * t), 180, 40)
    return (240, round(180 - 280 * (t - 0.5)), 40)


def quat_from_z(direction: Vec3) -> Wxyz:
    """The shortest rotation taking +Z onto a direction, as a unit quaternion (w, x, y, z).

    Args:
        direction: any non-zero vector (it is normalised).

    Returns:
        (w, x, y, z); the identity for a zero vector.
    """
    x, y, z = direction
    norm = math.sqrt(x * x + y * y + z * z)
    if norm == 0.0:
        return (1.0, 0.0, 0.0, 0.0)
    x, y, z = x / norm, y / norm, z / norm
    if z < -1.0 + 1e-9:
        return (0.0, 1.0, 0.0, 0.0)
    # q = (1 + ẑ·u, ẑ × u) normalised, with ẑ × u = (−y, x, 0).
    w = 1.0 + z
    scale = 1.0 / math.sqrt(w * w + x * x + y * y)
    return (w * scale, -y * scale, x * scale, 0.0)


def _quat_x(angle_rad: float) -> Wxyz:
    return (math.cos(0.5 * angle_rad), math.sin(0.5 * angle_rad), 0.0, 0.0)


def _quat_thigh(alpha_rad: float, beta_rad: float) -> Wxyz:
    """R_y(β)·R_x(α) as a quaternion q_y(β)⊗q_x(α)."""
    ca, sa = math.cos(0.5 * alpha_rad), math.sin(0.5 * alpha_rad)
    cb, sb = math.cos(0.5 * beta_rad), math.sin(0.5 * beta_rad)
    return (cb * ca, cb * sa, sb * ca, -sb * sa)


def _unrotate(alpha_rad: float, beta_rad: float, v: Vec3) -> Vec3:
    """Rᵀ·v = R_x(−α)·R_y(−β)·v: a world vector in the thigh frame (same unit)."""
    ca, sa = math.cos(alpha_rad), math.sin(alpha_rad)
    cb, sb = math.cos(beta_rad), math.sin(beta_rad)
    x, y, z = v
    x1, z1 = cb * x - sb * z, sb * x + cb * z
    return (x1, ca * y + sa * z1, -sa * y + ca * z1)


def _m(point_mm: Vec3) -> tuple[float, float, float]:
    return (point_mm[0] * M_PER_MM, point_mm[1] * M_PER_MM, point_mm[2] * M_PER_MM)


def _finite(values: tuple[float, ...]) -> bool:
    return all(math.isfinite(value) for value in values)


def _fmt(value: float, spec: str, unit: str) -> str:
    return f"{value:{spec}} {unit}" if math.isfinite(value) else "—"


@dataclass(slots=True)
class _Actuator:
    frame: viser.FrameHandle
    body: viser.CylinderHandle
    rod: viser.CylinderHandle
    body_length_mm: float
    in_thigh: bool
    near_end: bool = False


class RobotScene:
    """The robot, its reference path, the actual path and a readout, in one viser server.

    Args:
        server: the running viser server.
        setup: the robot shown (geometry in mm, limits, hip if known).
        trail_length: the most vertices the trail keeps (its oldest are dropped).
        trail_step_mm: a new trail vertex is added once the pedal moved this far, mm.
        trail_period_s: the trail's geometry is re-sent at most this often, s (it is the
            heaviest message; the robot itself is updated on every draw).
        error_scale_mm: the |error| drawn fully red, mm.
        mcf_mm_per_n: arrow length per newton of filtered MCF, mm/N.
        readout_period_s: the numbers in the label and the readout change at most this often,
            s (a change of state, mode or pose problem shows at once).
    """

    def __init__(
        self,
        server: viser.ViserServer,
        setup: ViewSetup,
        *,
        trail_length: int = 400,
        trail_step_mm: float = 2.0,
        trail_period_s: float = 1.0 / 15.0,
        error_scale_mm: float = 20.0,
        mcf_mm_per_n: float = 2.0,
        readout_period_s: float = 0.1,
    ) -> None:
        if trail_length < 2:
            raise ValueError(f"trail_length must be ≥ 2, got {trail_length}")
        if not error_scale_mm > 0.0:
            raise ValueError(f"error_scale_mm must be > 0, got {error_scale_mm}")
        self.server = server
        self.setup = setup
        self.error_scale_mm = error_scale_mm
        self.mcf_mm_per_n = mcf_mm_per_n
        self._trail_step_mm = trail_step_mm
        self._trail_period_s = trail_period_s
        self._trail: collections.deque[tuple[float, float, float, float]] = collections.deque(
            maxlen=trail_length
        )
        self._trail_dirty = False
        self._trail_sent_s = -math.inf
        self._readout_period_s = readout_period_s
        self._readout_sent_s = -math.inf
        self._readout_key: tuple[object, ...] | None = None
        self._last_tick: int | None = None
        self._trajectory: object = None
        self._arrow_visible = False
        self._angles = JointAngles(0.0, 0.0, 0.0)
        self.pose_problem: str | None = None
        """Why the last snapshot's pose could not be drawn (None when it was)."""
        self.points: LinkagePoints | None = None
        """The linkage as last drawn, mm."""

        geometry = setup.geometry
        scene = server.scene
        scene.add_grid(
            "/ground",
            width=2.0,
            height=2.0,
            cell_size=0.1,
            section_size=0.5,
            position=(0.15, -0.45, -0.06),
        )
        self.base = scene.add_box(
            "/robot/base",
            color=_STEEL,
            dimensions=(0.6, 0.7, 0.04),
            position=(0.15, 0.1, -0.04),
        )
        self._segment("/robot/base_oa1", (0, 0, 0), (0, geometry.a1_mm, 0), 18.0, _STEEL)
        self._segment("/robot/base_oa2", (0, 0, 0), (geometry.a2_mm, 0, 0), 18.0, _STEEL)
        scene.add_icosphere("/robot/joint_o", radius=0.03, color=_JOINT)
        self.pins: dict[str, viser.IcosphereHandle] = {}
        """Mount pins by linkage point name ("a1", "b1", "c3", "c2", …); the thigh's and the
        shank's pins are given in their frame."""
        self.pins["a1"] = scene.add_icosphere(
            "/robot/pin_a1", radius=0.014, color=_JOINT, position=_m((0.0, geometry.a1_mm, 0.0))
        )
        self.pins["a2"] = scene.add_icosphere(
            "/robot/pin_a2", radius=0.014, color=_JOINT, position=_m((geometry.a2_mm, 0.0, 0.0))
        )

        # The thigh frame is turned by R; its children are given in the frame of OD.
        self.thigh = scene.add_frame("/robot/thigh", show_axes=False)
        l1 = geometry.l1_mm
        l_ob = geometry.l_ob_mm
        c_z = l1 - geometry.m1_mm
        self.od_link = self._segment("/robot/thigh/od", (0, 0, 0), (0, 0, l1), 16.0, _LINK)
        self._segment("/robot/thigh/bb1", (0, 0, l_ob), (0, geometry.b1_mm, l_ob), 9.0, _STEEL)
        self._segment("/robot/thigh/bb2", (0, 0, l_ob), (geometry.b2_mm, 0, l_ob), 9.0, _STEEL)
        self._segment("/robot/thigh/cc3", (0, 0, c_z), (0, -geometry.a3_mm, c_z), 9.0, _STEEL)
        for name, point in (
            ("pin_b1", (0.0, geometry.b1_mm, l_ob)),
            ("pin_b2", (geometry.b2_mm, 0.0, l_ob)),
            ("pin_c3", (0.0, -geometry.a3_mm, c_z)),
        ):
            self.pins[name.removeprefix("pin_")] = scene.add_icosphere(
                f"/robot/thigh/{name}", radius=0.012, color=_JOINT, position=_m(point)
            )
        scene.add_icosphere(
            "/robot/thigh/joint_d", radius=0.025, color=_JOINT, position=_m((0.0, 0.0, l1))
        )

        # The shank frame sits at D, turned by R_x(γ): DF runs along its +Z and the inside of the
        # elbow (toward O) is its −Y.
        self.shank = scene.add_frame(
            "/robot/thigh/shank", show_axes=False, position=_m((0.0, 0.0, l1))
        )
        l2 = geometry.l2_mm
        m2 = geometry.m2_mm
        self.df_link = self._segment("/robot/thigh/shank/df", (0, 0, 0), (0, 0, l2), 14.0, _LINK)
        self._segment("/robot/thigh/shank/c1c2", (0, 0, m2), (0, -geometry.b3_mm, m2), 9.0, _STEEL)
        self.pins["c2"] = scene.add_icosphere(
            "/robot/thigh/shank/pin_c2",
            radius=0.012,
            color=_JOINT,
            position=_m((0.0, -geometry.b3_mm, m2)),
        )
        self.pedal = scene.add_box(
            "/robot/thigh/shank/pedal",
            color=_PEDAL,
            dimensions=(0.22, 0.12, 0.02),
            position=_m((0.0, 0.0, l2)),
        )
        self.label = scene.add_label(
            "/robot/thigh/shank/readout",
            "",
            position=_m((0.0, 0.0, l2 + 60.0)),
            anchor="bottom-left",
        )

        # Each actuator is a frame at its base pin with +Z toward its rod pin: actuators 1
        # and 2 stand on the base, actuator 3 on OD (so it rides in the thigh frame).
        self.actuators: tuple[_Actuator, ...] = (
            self._make_actuator("/robot/actuators/1", (0.0, geometry.a1_mm, 0.0), False),
            self._make_actuator("/robot/actuators/2", (geometry.a2_mm, 0.0, 0.0), False),
            self._make_actuator("/robot/thigh/actuator_3", (0.0, -geometry.a3_mm, c_z), True),
        )
        self.mcf_arrow = scene.add_arrows(
            "/mcf",
            points=np.zeros((1, 2, 3), dtype=np.float32),
            colors=_PUSH,
            shaft_radius=0.006,
            head_radius=0.016,
            head_length=0.035,
            visible=False,
        )
        self.reference = scene.add_line_segments(
            "/reference",
            points=np.zeros((1, 2, 3), dtype=np.float32),
            colors=_REFERENCE,
            thickness=0.004,
            visible=False,
        )
        self.trail = scene.add_line_segments(
            "/trail",
            points=np.zeros((1, 2, 3), dtype=np.float32),
            colors=(40, 180, 40),
            thickness=0.006,
            visible=False,
        )
        self._readout_folder = server.gui.add_folder("Live", order=0)
        with self._readout_folder:
            self.readout = server.gui.add_markdown(f"**{setup.robot_name}** — waiting for data")
        server.initial_camera.position = (1.9, -0.05, 0.95)
        server.initial_camera.look_at = (0.0, -0.45, 0.35)

    # -- construction helpers ------------------------------------------------------------------

    def _segment(
        self, name: str, start_mm: Vec3, end_mm: Vec3, radius_mm: float, color: Rgb
    ) -> viser.CylinderHandle:
        position, wxyz, length_mm = _segment_pose(start_mm, end_mm)
        return self.server.scene.add_cylinder(
            name,
            radius=radius_mm * M_PER_MM,
            height=length_mm * M_PER_MM,
            color=color,
            position=position,
            wxyz=wxyz,
            radial_segments=16,
        )

    def _make_actuator(self, name: str, base_pin_mm: Vec3, in_thigh: bool) -> _Actuator:
        # The body is shorter than the shortest pin-to-pin length, so the rod always shows.
        body_length_mm = 0.8 * self.setup.geometry.stroke_min_mm
        scene = self.server.scene
        frame = scene.add_frame(name, show_axes=False, position=_m(base_pin_mm))
        body = scene.add_cylinder(
            f"{name}/body",
            radius=0.024,
            height=body_length_mm * M_PER_MM,
            color=_BODY,
            radial_segments=16,
            position=(0.0, 0.0, 0.5 * body_length_mm * M_PER_MM),
        )
        rod = scene.add_cylinder(
            f"{name}/rod", radius=0.011, height=0.1, color=_ROD, radial_segments=12
        )
        return _Actuator(
            frame=frame, body=body, rod=rod, body_length_mm=body_length_mm, in_thigh=in_thigh
        )

    # -- drawing -------------------------------------------------------------------------------

    def draw(self, snapshot: ViewSnapshot, now_s: float | None = None) -> None:
        """Show a snapshot: pose, actuators, MCF arrow, trail, reference and readout.

        Args:
            snapshot: the controller's state (mm, N, mm/s).
            now_s: monotonic time of the draw, s, for the trail's update period
                (default ``time.monotonic()``).
        """
        now = time.monotonic() if now_s is None else now_s
        points = self._pose_from(snapshot)
        with self.server.atomic():
            if points is not None:
                self._draw_pose(snapshot, points)
            self._draw_reference(snapshot)
            self._draw_mcf(snapshot, points if points is not None else self.points)
            self._draw_trail(snapshot, now)
            self._draw_readout(snapshot, now)
        if points is not None:
            self.points = points
        self._last_tick = snapshot.tick

    def _pose_from(self, snapshot: ViewSnapshot) -> LinkagePoints | None:
        lengths = snapshot.lengths_mm
        if not _finite(lengths):
            self.pose_problem = f"actuator lengths not finite {lengths}"
            return None
        try:
            angles = angles_from_lengths(lengths, self.setup.geometry)
        except KinematicsError as exc:
            self.pose_problem = str(exc)
            return None
        self.pose_problem = None
        self._angles = angles
        return linkage_points(angles, self.setup.geometry)

    def _draw_pose(self, snapshot: ViewSnapshot, points: LinkagePoints) -> None:
        alpha, beta, gamma = self._angles
        self.thigh.wxyz = _quat_thigh(alpha, beta)
        self.shank.wxyz = _quat_x(gamma)
        limits = self.setup.limits
        geometry = self.setup.geometry
        for actuator, (base_end, rod_end), length in zip(
            self.actuators, actuator_mounts(points), snapshot.lengths_mm, strict=True
        ):
            span = (rod_end[0] - base_end[0], rod_end[1] - base_end[1], rod_end[2] - base_end[2])
            if actuator.in_thigh:
                span = _unrotate(alpha, beta, span)
            span_mm = math.sqrt(span[0] ** 2 + span[1] ** 2 + span[2] ** 2)
            actuator.frame.wxyz = quat_from_z(span)
            # The rod reaches from its pin a little way into the body.
            rod_mm = span_mm - 0.95 * actuator.body_length_mm
            actuator.rod.position = (0.0, 0.0, (span_mm - 0.5 * rod_mm) * M_PER_MM)
            actuator.rod.height = rod_mm * M_PER_MM
            margin = min(length - geometry.stroke_min_mm, geometry.stroke_max_mm - length)
            near_end = margin < limits.stroke_margin_mm + _STROKE_WARNING_MM
            if near_end != actuator.near_end:
                actuator.rod.color = _ROD_NEAR_END if near_end else _ROD
                actuator.near_end = near_end

    def _draw_reference(self, snapshot: ViewSnapshot) -> None:
        trajectory = snapshot.trajectory
        if trajectory == self._trajectory:
            return
        if trajectory.kind == "circle":
            ring = np.asarray(trajectory.sample(128), dtype=np.float64)
            segments = np.stack([ring, np.roll(ring, -1, axis=0)], axis=1)
        else:
            ends = np.asarray(trajectory.sample(2), dtype=np.float64)
            segments = ends[np.newaxis, :, :]
        self.reference.points = (segments * M_PER_MM).astype(np.float32)
        self.reference.visible = True
        self._trajectory = trajectory
        # A new path starts a new trail.
        self._trail.clear()
        self._trail_dirty = True

    def _draw_mcf(self, snapshot: ViewSnapshot, points: LinkagePoints | None) -> None:
        force = snapshot.mcf_filtered_n
        show = points is not None and math.isfinite(force) and abs(force) >= _MIN_ARROW_N
        if show and points is not None:
            tail = self.setup.hip_mm if self.setup.hip_mm is not None else points.d
            f = points.f
            axis = (f[0] - tail[0], f[1] - tail[1], f[2] - tail[2])
            norm = math.sqrt(axis[0] ** 2 + axis[1] ** 2 + axis[2] ** 2)
            if norm > 0.0:
                scale = force * self.mcf_mm_per_n / norm
                tip = (f[0] + axis[0] * scale, f[1] + axis[1] * scale, f[2] + axis[2] * scale)
                self.mcf_arrow.points = np.array([[_m(f), _m(tip)]], dtype=np.float32)
                self.mcf_arrow.colors = np.array([_PUSH if force > 0 else _PULL], dtype=np.uint8)
            else:
                show = False
        if show != self._arrow_visible:
            self.mcf_arrow.visible = show
            self._arrow_visible = show

    def _draw_trail(self, snapshot: ViewSnapshot, now: float) -> None:
        if self._last_tick is not None and snapshot.tick < self._last_tick:
            self._trail.clear()
            self._trail_dirty = True
        pedal = snapshot.pedal_mm
        if _finite(pedal):
            if self._trail:
                x, y, z, _ = self._trail[-1]
                moved = math.dist((x, y, z), pedal)
            else:
                moved = math.inf
            if moved >= self._trail_step_mm:
                self._trail.append((pedal[0], pedal[1], pedal[2], snapshot.error_mm))
                self._trail_dirty = True
        if not self._trail_dirty or now - self._trail_sent_s < self._trail_period_s:
            return
        self._trail_sent_s = now
        self._trail_dirty = False
        if len(self._trail) < 2:
            self.trail.visible = False
            return
        data = np.asarray(self._trail, dtype=np.float64)
        xyz = data[:, :3] * M_PER_MM
        segments = np.stack([xyz[:-1], xyz[1:]], axis=1).astype(np.float32)
        self.trail.points = segments
        self.trail.colors = _trail_colors(data[:, 3], self.error_scale_mm)
        self.trail.visible = True

    def _draw_readout(self, snapshot: ViewSnapshot, now: float) -> None:
        key = (snapshot.state, snapshot.phase, snapshot.mode, snapshot.direction, self.pose_problem)
        if key == self._readout_key and now - self._readout_sent_s < self._readout_period_s:
            return
        self._readout_key = key
        self._readout_sent_s = now
        error = _fmt(snapshot.error_mm, "+.1f", "mm")
        speed = _fmt(snapshot.speed_mm_s, ".0f", "mm/s")
        self.label.text = f"e {error} · v {speed}"
        phase = f" · {snapshot.phase}" if snapshot.phase else ""
        lines = [
            f"**{self.setup.robot_name}** — {snapshot.state}{phase} · {snapshot.mode.upper()}"
            + (f" {snapshot.direction}" if snapshot.mode == "motomed" else ""),
            "",
            f"error **{error}** · speed **{speed}** · cycles **{snapshot.cycles}**",
            "",
            f"MCF {_fmt(snapshot.mcf_filtered_n, '+.1f', 'N')} filtered · "
            f"{_fmt(snapshot.mcf_raw_n, '+.1f', 'N')} raw · "
            f"path {_fmt(100.0 * snapshot.path_phase, '.0f', '%')} · "
            f"t {_fmt(snapshot.t_s, '.1f', 's')}",
        ]
        if self.pose_problem is not None:
            lines += ["", f"pose not drawn: {self.pose_problem}"]
        self.readout.content = "\n".join(lines)

    def remove(self) -> None:
        """Clear the server's scene and remove the readout (before drawing another robot)."""
        self.server.scene.reset()
        self._readout_folder.remove()


def _segment_pose(start_mm: Vec3, end_mm: Vec3) -> tuple[tuple[float, float, float], Wxyz, float]:
    """Pose (midpoint in m, orientation) and length (mm) of a cylinder from one point to another."""
    dx = end_mm[0] - start_mm[0]
    dy = end_mm[1] - start_mm[1]
    dz = end_mm[2] - start_mm[2]
    length = math.sqrt(dx * dx + dy * dy + dz * dz)
    mid = (start_mm[0] + 0.5 * dx, start_mm[1] + 0.5 * dy, start_mm[2] + 0.5 * dz)
    return _m(mid), quat_from_z((dx, dy, dz)), length


def _trail_colors(errors_mm: npt.NDArray[np.float64], scale_mm: float) -> npt.NDArray[np.uint8]:
    """Per-vertex colours (N − 1, 2, 3) for the N − 1 segments between N trail vertices; the
    vectorised form of ``error_color``."""
    finite = np.isfinite(errors_mm)
    t = np.minimum(np.abs(np.where(finite, errors_mm, 0.0)) / scale_mm, 1.0)
    low = t <= 0.5
    red = np.where(low, 40.0 + 400.0 * t, 240.0)
    green = np.where(low, 180.0, 180.0 - 280.0 * (t - 0.5))
    blue = np.full_like(t, 40.0)
    rgb = np.rint(np.stack([red, green, blue], axis=1))
    rgb[~finite] = 128.0
    vertex = rgb.astype(np.uint8)
    return np.stack([vertex[:-1], vertex[1:]], axis=1)
