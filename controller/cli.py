"""Controller commands of the ``helrr`` command line.

``add_commands`` registers each command with one function; each handler is a module-level
function ``_cmd_*`` taking the parsed arguments and returning the exit status. Heavy imports
(numpy, matplotlib, the simulator) happen inside the handlers so that ``helrr --help`` stays
fast. Bad input raises ``ValueError`` with a message naming the option; ``helrr.cli`` prints it
on one line and exits with status 2.

Commands:

- ``helrr experiment trajectory``: the trajectory measurements of the paper's Figs. 5–6.
- ``helrr experiment force-velocity``: the force and velocity measurements of Figs. 7–8.
- ``helrr controller``: one robot's controller process on the backend's robot link
  (``controller.link.runner``).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

if TYPE_CHECKING:
    from controller.experiments import CaseRun, ExperimentCase, RunConfig
    from controller.fpvc import FPVCParams

__all__ = ["add_commands"]

_PARAM_OPTIONS: Final = {
    "f_i": ("f_i_n", "--f-i"),
    "k_l": ("k_l_mm_per_n_s", "--k-l"),
    "v_lm": ("v_lm_mm_s", "--v-lm"),
    "k_n": ("k_n_per_s", "--k-n"),
}
"""argparse destination → (FPVCParams field, option), for the parameter overrides."""


def add_commands(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register the controller's commands on ``helrr``'s subcommand parser."""
    _add_experiment(subparsers)
    _add_controller(subparsers)


# -- helrr controller ---------------------------------------------------------------------------

TOKEN_ENV: Final = "HELRR_ROBOT_TOKEN"


def _add_controller(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    # Every default below comes from controller.defaults, and the help prints it from there
    # (an earlier help text said the streak was 3 while the code used 10).
    from controller import defaults  # noqa: PLC0415

    controller = subparsers.add_parser(
        "controller",
        help="run one robot's controller on the backend's robot link",
        description="Run the FPVC control loop of one robot (simulated or real, as its device "
        "file says), dial out to the backend's robot link with the robot token, and run the "
        "sessions the backend sends. Telemetry is journaled in --data-dir before it is sent. "
        f"The token comes from --robot-token-file or the {TOKEN_ENV} environment variable.",
    )
    controller.add_argument(
        "--device", type=Path, required=True, metavar="FILE", help="the robot's device file (TOML)"
    )
    controller.add_argument(
        "--backend", required=True, metavar="URL", help="the backend, e.g. http://127.0.0.1:8000"
    )
    controller.add_argument(
        "--robot-token-file",
        type=Path,
        metavar="F",
        help=f"file holding the robot token (else ${TOKEN_ENV})",
    )
    view = controller.add_mutually_exclusive_group()
    view.add_argument(
        "--view-port",
        type=int,
        default=defaults.VIEW_PORT,
        metavar="N",
        help=f"port of the 3-D view on 127.0.0.1 ({defaults.VIEW_PORT}; 0 = any free port)",
    )
    view.add_argument("--no-view", action="store_true", help="run without the 3-D view")
    controller.add_argument(
        "--data-dir",
        type=Path,
        default=defaults.DATA_DIR,
        metavar="D",
        help=f"data directory; the journal lives in D/journal ({defaults.DATA_DIR})",
    )
    controller.add_argument(
        "--period",
        type=float,
        default=defaults.PERIOD_S,
        metavar="S",
        help=f"control period until a session sets its own ({defaults.PERIOD_S:g} s)",
    )
    controller.add_argument(
        "--link-hold",
        type=float,
        default=defaults.LINK_HOLD_S,
        metavar="S",
        help=f"stop a session held this long without the backend ({defaults.LINK_HOLD_S:g} s)",
    )
    controller.add_argument(
        "--watchdog",
        type=float,
        default=defaults.WATCHDOG_S,
        metavar="S",
        help=f"halt the robot when no tick ran for this long ({defaults.WATCHDOG_S:g} s)",
    )
    controller.add_argument(
        "--seed", type=int, default=0, help="seed of the simulator and its virtual patient (0)"
    )
    controller.add_argument(
        "--max-missed-deadlines",
        type=int,
        default=None,
        metavar="N",
        help="between sessions: consecutive late ticks that make a deadline streak, a fault "
        "on a robot that enforces deadlines (modbus), a recorded warning on the simulator "
        f"({defaults.MAX_MISSED_DEADLINES}; sessions set their own)",
    )
    controller.add_argument(
        "--stale-periods",
        type=float,
        default=None,
        metavar="X",
        help="between sessions: a reading older than X periods is stale "
        f"({defaults.STALE_PERIODS:g}; sessions set their own)",
    )
    controller.add_argument(
        "--arm-after-ticks",
        type=int,
        default=defaults.ARM_AFTER_TICKS,
        metavar="N",
        help="arm the robot only after N on-time ticks since the last deadline streak, so a "
        f"slow start never faults ({defaults.ARM_AFTER_TICKS})",
    )
    controller.add_argument(
        "--journal-reserve",
        type=float,
        default=defaults.JOURNAL_RESERVE_S,
        metavar="S",
        help="refuse a session unless the data directory is writable and has room for S "
        f"seconds of journal at the session's rate ({defaults.JOURNAL_RESERVE_S:g} s)",
    )
    controller.add_argument(
        "--one-process",
        action="store_true",
        help="run the control loop in this process, beside the link and the view, instead of "
        "in a real-time process of its own (docs/realtime.md)",
    )
    controller.add_argument(
        "--no-realtime",
        action="store_true",
        help="do not ask for SCHED_FIFO, mlockall and the between-ticks garbage collector for "
        "the control loop (asked by default; granted only with the privilege, else a warning)",
    )
    controller.add_argument(
        "--spin",
        type=float,
        default=None,
        metavar="S",
        help="wake this long before each deadline and busy-wait the rest (0.0005 s; 0 = the "
        "timer alone; see docs/realtime.md)",
    )
    controller.add_argument(
        "--cpu", type=int, default=None, metavar="N", help="run the control loop on CPU N only"
    )
    controller.add_argument(
        "--sim-fault-socket",
        type=Path,
        default=None,
        metavar="PATH",
        help="DEBUG, simulator only: accept fault injections on this Unix socket "
        "(controller/robot/fault_socket.py); refused for a real robot",
    )
    controller.add_argument(
        "--uncalibrated",
        action="store_true",
        help="drive a hardware robot (modbus, canopen) without the calibration file "
        "commissioning writes beside the device file (docs/commissioning.md)",
    )
    controller.set_defaults(handler=_cmd_controller)


def _robot_token(args: argparse.Namespace) -> str:
    import os  # noqa: PLC0415

    path: Path | None = args.robot_token_file
    if path is not None:
        try:
            token = path.read_text(encoding="utf-8").strip()
        except OSError as exc:
            raise ValueError(f"--robot-token-file: cannot read {path}: {exc.strerror}") from exc
        if not token:
            raise ValueError(f"--robot-token-file: {path} is empty")
        return token
    token = os.environ.get(TOKEN_ENV, "").strip()
    if not token:
        raise ValueError(f"give --robot-token-file or set {TOKEN_ENV}")
    return token


def _cmd_controller(args: argparse.Namespace) -> int:
    import asyncio  # noqa: PLC0415

    from controller.clock import DEFAULT_SPIN_S  # noqa: PLC0415
    from controller.link.journal import JournalError  # noqa: PLC0415
    from controller.link.runner import ControllerApp, ControllerOptions  # noqa: PLC0415
    from controller.session import SafetyConfig  # noqa: PLC0415
    from controller.view.process import ViewProcessError  # noqa: PLC0415

    if not math.isfinite(args.link_hold) or args.link_hold <= 0.0:
        raise ValueError(f"--link-hold must be > 0 s, got {args.link_hold}")
    safety: dict[str, Any] = {}
    if args.max_missed_deadlines is not None:
        safety["max_missed_deadlines"] = args.max_missed_deadlines
    if args.stale_periods is not None:
        safety["stale_periods"] = args.stale_periods
    options = ControllerOptions(
        device_path=args.device,
        backend_url=args.backend,
        token=_robot_token(args),
        data_dir=args.data_dir,
        view_port=None if args.no_view else args.view_port,
        period_s=args.period,
        seed=args.seed,
        watchdog_s=args.watchdog,
        link_hold_s=args.link_hold,
        realtime=not args.no_realtime,
        spin_s=DEFAULT_SPIN_S if args.spin is None else args.spin,
        cpu=args.cpu,
        idle_safety=SafetyConfig(**safety),
        sim_fault_socket=args.sim_fault_socket,

        arm_after_ticks=args.arm_after_ticks,
        journal_reserve_s=args.journal_reserve,
        uncalibrated=args.uncalibrated,
        loop_process=not args.one_process,
    )
    app = ControllerApp(options)
    try:
        return asyncio.run(app.run())
    except (JournalError, ViewProcessError) as exc:
        # Not bad input, but no traceback either: one line, and a non-zero status.
        print(f"helrr controller: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 1


# -- helrr experiment ---------------------------------------------------------------------------


def _add_experiment(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    experiment = subparsers.add_parser(
        "experiment",
        help="reproduce the paper's experiments on the simulated robot",
        description="Reproduce the experiments of Tian et al. (2024) §3.1–3.2 on the simulated "
        "HE-LRR with a virtual patient, run by the real control loop.",
    )
    kinds = experiment.add_subparsers(dest="experiment", metavar="EXPERIMENT", required=True)
    trajectory = kinds.add_parser(
        "trajectory",
        help="Figs. 5-6: convergence to the circle and the line from off-path starts",
        description="The four starts of Figs. 5-6 (circle outside/inside in MOTomed, line "
        "above/below in CPM): time to 5 mm and to 10 % of the initial error, and the error "
        "from 4 s on. --start X,Y,Z runs one custom start instead.",
    )
    _add_run_options(trajectory)
    trajectory.set_defaults(handler=_cmd_experiment_trajectory)
    force_velocity = kinds.add_parser(
        "force-velocity",
        help="Figs. 7-8: MCF, desired and actual speed, and the Eq. 20 map check",
        description="MOTomed clockwise and counter-clockwise, CPM forward and backward, from "
        "the path: the filtered MCF, desired and actual tangential speed, and how closely the "
        "actual speed follows the Eq. 20 map of the force.",
    )
    _add_run_options(force_velocity)
    force_velocity.set_defaults(handler=_cmd_experiment_force_velocity)


def _add_run_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--plots", metavar="DIR", type=Path, help="write PNG figures into DIR")
    parser.add_argument(
        "--duration", type=float, default=10.0, metavar="S", help="seconds per case (10)"
    )
    parser.add_argument("--seed", type=int, default=0, help="random seed (0)")
    parser.add_argument(
        "--period",
        type=float,
        default=0.002,
        metavar="S",
        help="control period: 0.002 (default), 0.005 or 0.01 s",
    )
    parser.add_argument(
        "--params", default="default", metavar="PRESET", help="FPVC preset: default, paper-literal"
    )
    parser.add_argument("--f-i", type=float, metavar="N", help="override F_i, N")
    parser.add_argument("--k-l", type=float, metavar="MM_PER_N_S", help="override k_l, mm/(N·s)")
    parser.add_argument("--v-lm", type=float, metavar="MM_S", help="override V_lm, mm/s")
    parser.add_argument("--k-n", type=float, metavar="PER_S", help="override k_n, 1/s")
    parser.add_argument(
        "--feedforward", action="store_true", help="run with the planner's feed-forward on"
    )
    parser.add_argument(
        "--compare",
        action="store_true",
        help="run every case with plain FPVC and with the feed-forward, side by side",
    )
    parser.add_argument(
        "--start",
        metavar="X,Y,Z",
        help="one custom start point, mm in {O-XYZ} (write --start=X,Y,Z if X is negative)",
    )
    # Choices are checked by the handler, so that a wrong one is a one-line error like the rest.
    parser.add_argument(
        "--mode", default="motomed", metavar="{motomed,cpm}", help="mode of a --start case"
    )
    parser.add_argument(
        "--direction", default="ccw", metavar="{ccw,cw}", help="MOTomed direction of --start"
    )


def _params_from(args: argparse.Namespace) -> FPVCParams:
    """The preset named by --params with the --f-i/--k-l/--v-lm/--k-n overrides, validated."""
    from pydantic import ValidationError  # noqa: PLC0415

    from controller.fpvc import PRESETS, FPVCParams  # noqa: PLC0415

    preset = PRESETS.get(args.params)
    if preset is None:
        raise ValueError(
            f"--params: unknown preset {args.params!r} (known: {', '.join(sorted(PRESETS))})"
        )
    values = preset.model_dump()
    options: dict[str, str] = {}
    for dest, (name, option) in _PARAM_OPTIONS.items():
        value = getattr(args, dest)
        options[name] = option
        if value is not None:
            values[name] = value
    if args.feedforward:
        values["feedforward"] = True
    try:
        return FPVCParams.model_validate(values)
    except ValidationError as exc:
        problems = []
        for error in exc.errors():
            name = str(error["loc"][0]) if error["loc"] else "params"
            problems.append(f"{options.get(name, name)}: {error['msg']}")
        raise ValueError("; ".join(problems)) from exc


def _parse_start(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    try:
        x, y, z = (float(part) for part in parts)
    except ValueError:
        raise ValueError(f"--start must be three numbers X,Y,Z in mm, got {text!r}") from None
    if not all(math.isfinite(c) for c in (x, y, z)):
        raise ValueError(f"--start must be finite, got {text!r}")
    return (x, y, z)


def _config_from(args: argparse.Namespace) -> RunConfig:
    from controller.device import load_default_device  # noqa: PLC0415
    from controller.experiments import RunConfig  # noqa: PLC0415

    if args.compare and args.feedforward:
        raise ValueError(
            "--compare already runs with and without the feed-forward: drop --feedforward"
        )
    return RunConfig(
        duration_s=args.duration,
        seed=args.seed,
        period_s=args.period,
        params=_params_from(args),
        device=load_default_device(),
    )


def _cases_from(
    args: argparse.Namespace, defaults: tuple[ExperimentCase, ...], config: RunConfig
) -> tuple[ExperimentCase, ...]:
    from controller.experiments import custom_case, validate_start  # noqa: PLC0415

    if args.start is None:
        return defaults
    if args.mode not in ("motomed", "cpm"):
        raise ValueError(f"--mode must be 'motomed' or 'cpm', got {args.mode!r}")
    if args.direction not in ("ccw", "cw"):
        raise ValueError(f"--direction must be 'ccw' or 'cw', got {args.direction!r}")
    start = _parse_start(args.start)
    assert config.device is not None
    validate_start(start, args.mode, config.device)
    return (custom_case(start, args.mode, args.direction),)


def _variants(args: argparse.Namespace, config: RunConfig) -> list[RunConfig]:
    if args.compare:
        return [config.with_feedforward(False), config.with_feedforward(True)]
    return [config]


def _jsonable(value: Any) -> Any:
    """Dataclass/tuple/float tree → JSON values; NaN and ±inf become null."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value


def _run_header(config: RunConfig, variants: list[RunConfig]) -> dict[str, Any]:
    return {
        "duration_s": config.duration_s,
        "period_s": config.period_s,
        "seed": config.seed,
        "params": config.params.model_dump(),
        "feedforward_variants": [v.params.feedforward for v in variants],
    }


def _case_fields(run: CaseRun) -> dict[str, Any]:
    case = run.case
    return {
        "name": case.name,
        "description": case.description,
        "figure": case.figure,
        "mode": case.mode,
        "direction": case.direction if case.mode == "motomed" else None,
        "start_mm": list(case.start_mm),
        "feedforward": run.config.params.feedforward,
        "final_state": run.final_state,
        "finished": run.finished,
        "end_reason": run.end_reason,
        "safety_events": list(run.safety_events),
    }


def _fmt(value: float | None, spec: str = ".2f") -> str:
    return "—" if value is None or not math.isfinite(value) else format(value, spec)


def _percent(fraction: float | None) -> str:
    if fraction is None or not math.isfinite(fraction):
        return "—"
    return f"{round(100 * fraction) + 0:+d}%"  # + 0 turns a rounded −0 into 0


def _print_notes(records: list[dict[str, Any]]) -> None:
    """One line per run that did not simply run its course: safety events, unfinished."""
    for r in records:
        events: list[str] = r["safety_events"]
        if not events and r["finished"] and r["final_state"] == "stopped":
            continue
        counts = ", ".join(f"{kind} ×{events.count(kind)}" for kind in dict.fromkeys(events))
        print(
            f"note: {r['name']} (feed-forward {'on' if r['feedforward'] else 'off'}): "
            f"{len(events)} safety event(s){' (' + counts + ')' if counts else ''}; "
            f"{r['end_reason']}"
        )


_CHATTY_LOGGERS: Final = ("controller.states", "controller.loop", "controller.robot")
"""Loggers that say a few INFO lines per session: noise when an experiment runs a dozen."""


def _quiet_sessions(args: argparse.Namespace) -> None:
    if not getattr(args, "verbose", False):
        for name in _CHATTY_LOGGERS:
            logging.getLogger(name).setLevel(logging.WARNING)


# -- helrr experiment trajectory ----------------------------------------------------------------


def _cmd_experiment_trajectory(args: argparse.Namespace) -> int:
    from controller.experiments import TRAJECTORY_CASES, run_cases, trajectory_metrics  # noqa: PLC0415

    _quiet_sessions(args)
    config = _config_from(args)
    cases = _cases_from(args, TRAJECTORY_CASES, config)
    variants = _variants(args, config)
    runs = {v.params.feedforward: run_cases(cases, v) for v in variants}
    records: list[dict[str, Any]] = []
    for variant_runs in runs.values():
        for run in variant_runs:
            metrics = trajectory_metrics(run)
            records.append(
                {
                    **_case_fields(run),
                    "paper_initial_error_mm": run.case.paper_initial_error_mm,
                    "criterion": run.case.criterion,
                    **asdict(metrics),
                }
            )
    if args.plots is not None:
        _trajectory_plots(args.plots, runs)
    if args.json:
        document = {"experiment": "trajectory", **_run_header(config, variants), "cases": records}
        print(json.dumps(_jsonable(document), allow_nan=False, indent=2))
    elif args.compare:
        _print_trajectory_comparison(records)
    else:
        _print_trajectory_table(records)
    return 0


def _trajectory_plots(directory: Path, runs: dict[bool, list[CaseRun]]) -> None:
    from controller.plots import plot_feedforward_comparison, plot_trajectory  # noqa: PLC0415

    for feedforward, variant_runs in runs.items():
        suffix = "_feedforward" if feedforward else ""
        label = " with feed-forward" if feedforward else ""
        circle = [r for r in variant_runs if r.case.mode == "motomed"]
        line = [r for r in variant_runs if r.case.mode == "cpm"]
        custom = any(not r.case.figure for r in variant_runs)
        if custom:
            plot_trajectory(
                variant_runs, directory / f"custom_trajectory{suffix}.png", f"Custom start{label}"
            )
            continue
        if circle:
            plot_trajectory(
                circle,
                directory / f"fig5_motomed_trajectory{suffix}.png",
                f"MOTomed mode: trajectory measurement (cf. the paper's Fig. 5){label}",
            )
        if line:
            plot_trajectory(
                line,
                directory / f"fig6_cpm_trajectory{suffix}.png",
                f"CPM mode: trajectory measurement (cf. the paper's Fig. 6){label}",
            )
    if False in runs and True in runs:
        plot_feedforward_comparison(
            runs[False],
            runs[True],
            directory / "feedforward_comparison.png",
            "Signed error: plain FPVC vs FPVC with the lag/curvature feed-forward",
        )


def _print_trajectory_table(records: list[dict[str, Any]]) -> None:
    header = (
        f"{'case':<16} {'ff':<3} {'start (mm)':<20} {'e0 (mm)':>8} {'t→5mm':>7} {'t→10%':>7} "
        f"{'paper':>7} {'dev':>7} {'RMS≥4s':>7} {'max≥4s':>7}  state"
    )
    print(header)
    print("-" * len(header))
    for r in records:
        start = "(" + ", ".join(f"{c:g}" for c in r["start_mm"]) + ")"
        deviation = r["deviation"]
        print(
            f"{r['name']:<16} {'on' if r['feedforward'] else 'off':<3} {start:<20} "
            f"{r['initial_error_mm']:>+8.2f} {_fmt(r['time_to_5mm_s']):>7} "
            f"{_fmt(r['time_to_10pct_s']):>7} {_fmt(r['paper_time_s']):>7} "
            f"{_percent(deviation):>7} "
            f"{_fmt(r['rms_error_after_4s_mm']):>7} {_fmt(r['max_abs_error_after_4s_mm']):>7}  "
            f"{r['final_state']}"
        )
    print(
        "times in s since the session start; 'paper' is the paper's time under the case's "
        "criterion (circle: 5 mm, line: 10 % of e0); errors in mm"
    )
    _print_notes(records)


def _print_trajectory_comparison(records: list[dict[str, Any]]) -> None:
    plain = [r for r in records if not r["feedforward"]]
    fed = {r["name"]: r for r in records if r["feedforward"]}
    header = (
        f"{'case':<16} {'crit':<5} {'paper':>6} | {'t plain':>7} {'t ff':>7} | "
        f"{'RMS≥4s plain':>12} {'RMS≥4s ff':>10} | {'max≥4s plain':>12} {'max≥4s ff':>10}"
    )
    print(header)
    print("-" * len(header))
    for a in plain:
        b = fed[a["name"]]
        key = "time_to_5mm_s" if a["criterion"] != "10pct" else "time_to_10pct_s"
        print(
            f"{a['name']:<16} {a['criterion'] or '5mm':<5} {_fmt(a['paper_time_s']):>6} | "
            f"{_fmt(a[key]):>7} {_fmt(b[key]):>7} | "
            f"{_fmt(a['rms_error_after_4s_mm']):>12} {_fmt(b['rms_error_after_4s_mm']):>10} | "
            f"{_fmt(a['max_abs_error_after_4s_mm']):>12} {_fmt(b['max_abs_error_after_4s_mm']):>10}"
        )
    print("times in s under the case's criterion; errors in mm from 4 s to the end of the run")
    _print_notes(records)


# -- helrr experiment force-velocity ------------------------------------------------------------


def _cmd_experiment_force_velocity(args: argparse.Namespace) -> int:
    from controller.experiments import FORCE_VELOCITY_CASES, force_velocity_metrics, run_cases  # noqa: PLC0415

    _quiet_sessions(args)
    config = _config_from(args)
    cases = _cases_from(args, FORCE_VELOCITY_CASES, config)
    variants = _variants(args, config)
    runs = {v.params.feedforward: run_cases(cases, v) for v in variants}
    records = [
        {**_case_fields(run), **asdict(force_velocity_metrics(run))}
        for variant_runs in runs.values()
        for run in variant_runs
    ]
    if args.plots is not None:
        _force_velocity_plots(args.plots, runs)
    if args.json:
        document = {
            "experiment": "force-velocity",
            **_run_header(config, variants),
            "cases": records,
        }
        print(json.dumps(_jsonable(document), allow_nan=False, indent=2))
    else:
        _print_force_velocity_table(records)
    return 0


def _force_velocity_plots(directory: Path, runs: dict[bool, list[CaseRun]]) -> None:
    from controller.plots import plot_force_velocity, plot_speed_map  # noqa: PLC0415

    for feedforward, variant_runs in runs.items():
        suffix = "_feedforward" if feedforward else ""
        label = " with feed-forward" if feedforward else ""
        if any(not r.case.figure for r in variant_runs):
            plot_force_velocity(
                variant_runs, directory / f"custom_force_velocity{suffix}.png", f"Custom{label}"
            )
        else:
            motomed = [r for r in variant_runs if r.case.mode == "motomed"]
            cpm = [r for r in variant_runs if r.case.mode == "cpm"]
            plot_force_velocity(
                motomed,
                directory / f"fig7_motomed_force_velocity{suffix}.png",
                f"MOTomed mode: force and velocity (cf. the paper's Fig. 7){label}",
            )
            plot_force_velocity(
                cpm,
                directory / f"fig8_cpm_force_velocity{suffix}.png",
                f"CPM mode: force and velocity (cf. the paper's Fig. 8){label}",
            )
        plot_speed_map(
            variant_runs,
            directory / f"eq20_speed_map{suffix}.png",
            f"Actual tangential speed against the Eq. 20 map{label}",
        )


def _print_force_velocity_table(records: list[dict[str, Any]]) -> None:
    header = (
        f"{'case':<14} {'ff':<3} {'push N':>7} {'pull N':>7} {'v_d mean':>8} {'v mean':>7} "
        f"{'cpm':>5} {'lag ms':>6} {'map RMS':>7} {'r':>6} {'dir ok':>6}  state"
    )
    print(header)
    print("-" * len(header))
    for r in records:
        print(
            f"{r['name']:<14} {'on' if r['feedforward'] else 'off':<3} "
            f"{_fmt(r['peak_push_n'], '.1f'):>7} {_fmt(r['peak_pull_n'], '.1f'):>7} "
            f"{_fmt(r['mean_desired_speed_mm_s'], '.1f'):>8} "
            f"{_fmt(r['mean_actual_speed_mm_s'], '.1f'):>7} {_fmt(r['cadence_cpm'], '.1f'):>5} "
            f"{_fmt(1000 * r['map_lag_s'], '.0f'):>6} {_fmt(r['map_rms_deviation_mm_s']):>7} "
            f"{_fmt(r['map_correlation'], '.3f'):>6} "
            f"{_fmt(100 * r['direction_agreement'], '.0f'):>5}%  {r['final_state']}"
        )
    print(
        "forces: filtered MCF; speeds mm/s along the intended direction; 'map' compares the "
        "actual speed with Eq. 20 of the force after the fitted lag"
    )
    _print_notes(records)
