/** Figures derived from a session's record, shared by the history, live and report pages. */
import type { Session } from "../api/types";
import { DEFAULT_CADENCE_PER_MIN } from "./path";

/** The summary's numbers (the controller's end-of-session report), each possibly missing. */
export interface SummaryFigures {
  duration_s: number | null;
  cycles: number | null;
  cadence_per_min: number | null;
  rms_error_mm: number | null;
  mean_speed_mm_s: number | null;
  distance_mm: number | null;
  mav_n: number | null;
  rms_n: number | null;
  var_n2: number | null;
  var_mean_removed_n2: number | null;
  zc: number | null;
  dropped_samples: number | null;
  reason: string | null;
}

function numberOrNull(value: unknown): number | null {
  return typeof value === "number" && Number.isFinite(value) ? value : null;
}

export function summaryFigures(summary: Record<string, unknown> | null | undefined): SummaryFigures {
  const s = summary ?? {};
  const duration = numberOrNull(s.duration_s);
  const cycles = numberOrNull(s.cycles);
  return {
    duration_s: duration,
    cycles,
    cadence_per_min: duration && duration > 0 && cycles !== null ? (cycles * 60) / duration : null,
    rms_error_mm: numberOrNull(s.rms_error_mm),
    mean_speed_mm_s: numberOrNull(s.mean_speed_mm_s),
    distance_mm: numberOrNull(s.distance_mm),
    mav_n: numberOrNull(s.mav_n),
    rms_n: numberOrNull(s.rms_n),
    var_n2: numberOrNull(s.var_n2),
    var_mean_removed_n2: numberOrNull(s.var_mean_removed_n2),
    zc: numberOrNull(s.zc),
    dropped_samples: numberOrNull(s.dropped_samples),
    reason: typeof s.reason === "string" ? s.reason : null,
  };
}

/**
 * The cadence the session aims at, cycles/min: its cycle target over its duration when it has
 * both, else the protocol's default for the mode (8 MOTomed, 10 CPM; paper §3.3).
 */
export function targetCadencePerMin(session: Pick<Session, "mode" | "cycle_target" | "duration_target_s">): number {
  if (session.cycle_target && session.duration_target_s) {
    return (session.cycle_target * 60) / session.duration_target_s;
  }
  return DEFAULT_CADENCE_PER_MIN[session.mode];
}

export function isLive(status: Session["status"]): boolean {
  return status === "planned" || status === "running" || status === "paused";
}

/** The whole program's planned length, s (warm-up + active + cool-down), or null without a
 * duration target (a session that ends on its cycle count). */
export function targetDurationS(session: Pick<Session, "duration_target_s" | "program">): number | null {
  if (!session.duration_target_s) return null;
  const program = (session.program ?? {}) as { warmup_s?: unknown; cooldown_s?: unknown };
  const part = (value: unknown) => (typeof value === "number" && Number.isFinite(value) ? value : 0);
  return part(program.warmup_s) + session.duration_target_s + part(program.cooldown_s);
}

/** Program phase names of the robot's status (controller/states.py) as the live page says them. */
const PHASE_NAMES: Record<string, string> = {
  warmup: "warm-up (passive)",
  active: "active (FPVC)",
  cooldown: "cool-down (passive)",
  approach: "approach to the path's start",
  passive: "passive (the robot moves the leg)",
  assisted: "active-assisted (FPVC with a minimum speed)",
};

/**
 * What the phase card says: the program phase while the session runs, and otherwise the
 * session's own state (a paused session is paused, an ended one says how it ended), so the
 * card never shows a phase that is not happening.
 */
export function phaseText(status: Session["status"], robotState: string | null, phase: string | null): string {
  const named = phase === null ? null : PHASE_NAMES[phase] ?? phase;
  if (status === "planned") return "not started";
  if (status === "paused") return named ? `paused (in ${named})` : "paused";
  if (status === "completed") return "completed";
  if (status === "aborted") return "aborted";
  if (status === "fault") return "stopped by a fault";
  if (robotState === "fault" || robotState === "estop") return "stopped";
  return named ?? "running";
}

/** Why Start cannot be pressed now, in the therapist's words (empty when it can). */
export function startBlocker(robot: { online: boolean; state?: string | null; session_id?: string | null } | undefined): string {
  if (!robot) return "Waiting for the robot's state…";
  if (!robot.online) return "The robot is offline: Start is possible once it is back.";
  if (robot.state === "fault" || robot.state === "estop") return "Reset the robot first.";
  if (robot.state === "idle") return "The robot is getting ready; Start is possible in a moment.";
  if (robot.state === "running" || robot.state === "paused") return "The robot is running another session.";
  if (robot.state === "ready" || robot.state === "stopped") return "";
  return `The robot is ${robot.state ?? "connecting"}.`;
}
