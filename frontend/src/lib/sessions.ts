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
