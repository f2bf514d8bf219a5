/**
 * A program's segments (controller.session.SegmentSpec) as the plan form edits them and as
 * the live page and the report show them: minutes for the running time, cadence in rpm for a
 * passive segment (rpm = pedal speed × 60 / cycle length; the cycle is 2πr for the circle and
 * 2 × the length for the line, there and back), and the current segment from the segment
 * events ("2 of 5 · Active-assisted · 3:12 left").
 */
import type { SegmentSpec } from "../api/types";
import { clock } from "./format";

export type Training = SegmentSpec["training"];
export const TRAININGS: Training[] = ["passive", "active_assisted", "active"];
export const TRAINING_LABEL: Record<Training, string> = {
  passive: "Passive",
  active_assisted: "Active-assisted",
  active: "Active",
};
export const TRAINING_EXPLAIN: Record<Training, string> = {
  passive: "The robot moves the leg along the path at the set cadence; the patient need not push.",
  active_assisted: "The patient's push drives the pedal, which never goes slower than the minimum assisting speed.",
  active: "The patient's push alone drives the pedal (FPVC, Eq. 20).",
};
/** Most segments a program may have (controller.session.MAX_SEGMENTS). */
export const MAX_SEGMENTS = 50;
/** The longest segment, minutes (SegmentSpec.duration_s ≤ 4 h). */
export const MAX_SEGMENT_MIN = 240;

export interface SegmentForm {
  /** A stable key for the list while segments are added, removed and moved. */
  key: string;
  training: Training;
  minutes: string;
  /** MOTomed: "" keeps the session's current direction. */
  direction: "" | "ccw" | "cw";
  /** Passive: cycles per minute ("" : the program's passive speed). */
  cadence_rpm: string;
  /** Active-assisted: mm/s ("" : the controller's default). */
  min_speed_mm_s: string;
  label: string;
}

let nextKey = 0;
export function newSegmentForm(training: Training = "active", minutes = "5"): SegmentForm {
  return { key: `seg-${++nextKey}`, training, minutes, direction: "", cadence_rpm: "", min_speed_mm_s: "", label: "" };
}

export function rpmToSpeedMmS(rpm: number, cycleMm: number): number {
  return (rpm * cycleMm) / 60;
}

export function speedToRpm(speedMmS: number, cycleMm: number): number {
  return cycleMm > 0 ? (speedMmS * 60) / cycleMm : 0;
}

function trimmed(value: number, digits = 3): string {
  return String(Number(value.toFixed(digits)));
}

/** The SegmentSpec a form row stands for; the caller checked it with segmentProblems. */
export function segmentBody(form: SegmentForm, mode: "motomed" | "cpm", cycleMm: number): SegmentSpec {
  const spec: SegmentSpec = { training: form.training, duration_s: Number(form.minutes) * 60, label: form.label.trim() };
  if (mode === "motomed" && form.direction) spec.direction = form.direction;
  if (form.training === "passive" && form.cadence_rpm.trim() !== "") {
    spec.speed_mm_s = Number(rpmToSpeedMmS(Number(form.cadence_rpm), cycleMm).toFixed(3));
  }
  if (form.training === "active_assisted" && form.min_speed_mm_s.trim() !== "") {
    spec.min_speed_mm_s = Number(form.min_speed_mm_s);
  }
  return spec;
}

/** A form row for a stored segment (a template's, or the last session's). */
export function segmentForm(spec: SegmentSpec, cycleMm: number): SegmentForm {
  return {
    ...newSegmentForm(spec.training, trimmed(spec.duration_s / 60)),
    direction: spec.direction ?? "",
    cadence_rpm: spec.speed_mm_s != null ? trimmed(speedToRpm(spec.speed_mm_s, cycleMm), 2) : "",
    min_speed_mm_s: spec.min_speed_mm_s != null ? trimmed(spec.min_speed_mm_s) : "",
    label: spec.label ?? "",
  };
}

export interface SegmentProblem {
  key: string;
  label: string;
  problem: string;
}

/** Every reason the segments cannot be sent yet, each naming its row and field. */
export function segmentProblems(forms: SegmentForm[], cycleMm: number, maxSpeedMmS?: number): SegmentProblem[] {
  const out: SegmentProblem[] = [];
  if (forms.length === 0) out.push({ key: "segments", label: "Program", problem: "add at least one segment" });
  if (forms.length > MAX_SEGMENTS) out.push({ key: "segments", label: "Program", problem: `at most ${MAX_SEGMENTS} segments` });
  forms.forEach((f, i) => {
    const row = `Segment ${i + 1}`;
    const minutes = Number(f.minutes);
    if (f.minutes.trim() === "" || !Number.isFinite(minutes) || minutes <= 0 || minutes > MAX_SEGMENT_MIN) {
      out.push({ key: `segments.${i}.duration_s`, label: `${row} minutes`, problem: `must be more than 0 and at most ${MAX_SEGMENT_MIN}` });
    }
    if (f.training === "passive" && f.cadence_rpm.trim() !== "") {
      const rpm = Number(f.cadence_rpm);
      const speed = rpmToSpeedMmS(rpm, cycleMm);
      if (!Number.isFinite(rpm) || rpm <= 0) {
        out.push({ key: `segments.${i}.speed_mm_s`, label: `${row} cadence`, problem: "must be more than 0 rpm" });
      } else if (speed > (maxSpeedMmS ?? 300)) {
        out.push({ key: `segments.${i}.speed_mm_s`, label: `${row} cadence`,
          problem: `${trimmed(speed, 0)} mm/s pedal speed exceeds ${maxSpeedMmS !== undefined ? "the robot's cap" : "the most"} ${maxSpeedMmS ?? 300} mm/s` });
      }
    }
    if (f.training === "active_assisted" && f.min_speed_mm_s.trim() !== "") {
      const v = Number(f.min_speed_mm_s);
      if (!Number.isFinite(v) || v <= 0 || v > (maxSpeedMmS ?? 300)) {
        out.push({ key: `segments.${i}.min_speed_mm_s`, label: `${row} minimum assisting speed`, problem: `must be more than 0 and at most ${maxSpeedMmS ?? 300} mm/s` });
      }
    }
    if (f.label.length > 60) out.push({ key: `segments.${i}.label`, label: `${row} label`, problem: "at most 60 characters" });
  });
  return out;
}

/** The segments' running time, s (rows with no valid minutes count 0). */
export function totalSeconds(segments: Pick<SegmentSpec, "duration_s">[]): number {
  return segments.reduce((sum, s) => sum + (Number.isFinite(s.duration_s) && s.duration_s > 0 ? s.duration_s : 0), 0);
}

/** A segment's start as the controller reported it (a segment event). */
export interface SegmentMark {
  index: number;
  training: Training;
  label: string;
  direction: "ccw" | "cw" | null;
  time_s: number;
}

/** A segment's name for a marker or a list: its label, else its mode. */
export function segmentName(segment: { training: Training; label?: string | null }): string {
  return segment.label ? `${segment.label} (${TRAINING_LABEL[segment.training]})` : TRAINING_LABEL[segment.training];
}

export interface CurrentSegment {
  index: number;
  count: number;
  training: Training;
  label: string;
  leftS: number;
}

/**
 * The segment running at session time ``nowS``: the latest segment event at or before it, and
 * its planned running time less the time since it began (pauses count as running here, so
 * the time left may run ahead of the robot's while paused). Null before the first event.
 */
export function currentSegment(marks: SegmentMark[], segments: SegmentSpec[], nowS: number): CurrentSegment | null {
  let latest: SegmentMark | null = null;
  for (const m of marks) if (m.time_s <= nowS && (latest === null || m.time_s >= latest.time_s)) latest = m;
  if (latest === null) return null;
  const planned = segments[latest.index]?.duration_s ?? 0;
  return {
    index: latest.index,
    count: segments.length,
    training: latest.training,
    label: latest.label,
    leftS: Math.max(0, planned - (nowS - latest.time_s)),
  };
}

export function currentSegmentText(current: CurrentSegment): string {
  const name = current.label ? `${TRAINING_LABEL[current.training]} “${current.label}”` : TRAINING_LABEL[current.training];
  return `${current.index + 1} of ${current.count} · ${name} · ${clock(current.leftS)} left`;
}

/** Each segment's planned start, s after the first began (its running times in order). */
export function plannedStarts(segments: Pick<SegmentSpec, "duration_s">[]): number[] {
  const starts: number[] = [];
  let t = 0;
  for (const s of segments) {
    starts.push(t);
    t += s.duration_s;
  }
  return starts;
}

/** The telemetry phase code of the approach (controller/states.py Phase). */
const APPROACH_PHASE = 3;

/**
 * Where each segment began in a stored session, s of session time, from its telemetry: the
 * first segment when the approach ended (the first sample of another phase), the others its
 * planned running times later (a pause lengthens a segment in wall time, so a start after one
 * is shown early). A segment whose start lies past the last sample did not run (null).
 */
export function segmentStartsFromTelemetry(
  t: (number | null)[], phase: (number | null)[], segments: Pick<SegmentSpec, "duration_s">[],
): (number | null)[] {
  let first: number | null = null;
  let last: number | null = null;
  for (let i = 0; i < t.length; i++) {
    const ti = t[i];
    if (ti === null || ti === undefined) continue;
    last = ti;
    const p = phase[i];
    if (first === null && p !== null && p !== undefined && p !== APPROACH_PHASE) first = ti;
  }
  if (first === null || last === null) return segments.map(() => null);
  const start = first;
  const end = last;
  return plannedStarts(segments).map((offset) => (start + offset <= end ? start + offset : null));
}

/** Segment starts as planned, the first at ``firstS`` (session time): the current segment's
 * stand-in while no segment event has been seen. */
export function plannedMarks(segments: SegmentSpec[], firstS: number): SegmentMark[] {
  return plannedStarts(segments).map((offset, index) => {
    const segment = segments[index] as SegmentSpec;
    return { index, training: segment.training, label: segment.label ?? "", direction: segment.direction ?? null, time_s: firstS + offset };
  });
}
