/**
 * The reference paths in the sagittal plane (x = 0) of {O-XYZ}, mm, as DESIGN.md §5 defines
 * them: the circle (MOTomed) and the line segment P₀ + s·d, d = (0, cos θ, sin θ) (CPM).
 * Seen from +X with Y to the right and Z up, counter-clockwise turns +Y toward +Z.
 */
import type { TrajectorySpec } from "../api/types";

export type YZ = [number, number];

/** Default cadences of the virtual patient and the paper's protocol, cycles/min. */
export const DEFAULT_CADENCE_PER_MIN: Record<"motomed" | "cpm", number> = { motomed: 8, cpm: 10 };

export function lineDirection(inclinationDeg: number): YZ {
  const rad = (inclinationDeg * Math.PI) / 180;
  return [Math.cos(rad), Math.sin(rad)];
}

/** Points along the path (closed for the circle), as [ys, zs] in mm. */
export function samplePath(t: TrajectorySpec, n = 181): [number[], number[]] {
  const ys: number[] = [];
  const zs: number[] = [];
  if (t.kind === "circle") {
    const [, cy, cz] = t.center_mm ?? [0, -670, 470];
    const r = t.radius_mm ?? 100;
    for (let i = 0; i <= n; i++) {
      const a = (2 * Math.PI * i) / n;
      ys.push(cy + r * Math.cos(a));
      zs.push(cz + r * Math.sin(a));
    }
  } else {
    const [, y0, z0] = t.start_mm ?? [0, -810, 290];
    const [dy, dz] = lineDirection(t.inclination_deg ?? 10);
    const length = t.length_mm ?? 250;
    for (let i = 0; i <= n; i++) {
      const s = (length * i) / n;
      ys.push(y0 + s * dy);
      zs.push(z0 + s * dz);
    }
  }
  return [ys, zs];
}

/** One cycle's path length, mm: the circumference, or the segment there and back. */
export function cycleLengthMm(t: TrajectorySpec): number {
  return t.kind === "circle" ? 2 * Math.PI * (t.radius_mm ?? 100) : 2 * (t.length_mm ?? 250);
}

/** Mean pedal speed that keeps a cadence, mm/s. */
export function speedForCadenceMmS(t: TrajectorySpec, cyclesPerMin: number): number {
  return (cycleLengthMm(t) * cyclesPerMin) / 60;
}

/**
 * The knee of a two-link leg from O to the pedal (DESIGN.md §5, Eq. 2 in the plane, γ in (0, π)):
 * [y, z] of D, or null when the pedal is out of reach.
 */
export function kneeYZ(pedal: YZ, l1Mm: number, l2Mm: number): YZ | null {
  const [y, z] = pedal;
  const r = Math.hypot(y, z);
  if (r <= Math.abs(l1Mm - l2Mm) || r >= l1Mm + l2Mm) return null;
  const alpha = Math.atan2(-y, z) - Math.acos((l1Mm * l1Mm + r * r - l2Mm * l2Mm) / (2 * l1Mm * r));
  return [-l1Mm * Math.sin(alpha), l1Mm * Math.cos(alpha)];
}

/** Signed distance of a point from the path, mm (positive outside the circle / below the line). */
export function signedErrorMm(t: TrajectorySpec, p: YZ): number {
  if (t.kind === "circle") {
    const [, cy, cz] = t.center_mm ?? [0, -670, 470];
    return Math.hypot(p[0] - cy, p[1] - cz) - (t.radius_mm ?? 100);
  }
  const [, y0, z0] = t.start_mm ?? [0, -810, 290];
  const rad = ((t.inclination_deg ?? 10) * Math.PI) / 180;
  return Math.sin(rad) * (p[0] - y0) - Math.cos(rad) * (p[1] - z0);
}

/**
 * Where a session's path begins, and its approach ends (controller/approach.py start_point):
 * P₀ of the line, the top of the circle. [x, y, z] in mm.
 */
export function pathStart(t: TrajectorySpec): [number, number, number] {
  if (t.kind === "circle") {
    const [cx, cy, cz] = t.center_mm ?? [0, -670, 470];
    return [cx, cy, cz + (t.radius_mm ?? 100)];
  }
  const [x0, y0, z0] = t.start_mm ?? [0, -810, 290];
  return [x0, y0, z0];
}

/** Gentle ramp of the approach's speed profile, mm/s² (controller/approach.py ACCEL_MM_S2). */
export const APPROACH_ACCEL_MM_S2 = 50;

/**
 * The approach from the pedal to the path's start: its length (mm) and its time (s) at
 * ``speedMmS`` with the controller's trapezoidal profile (a triangle on a short way).
 */
export function approachOf(
  pedal: [number, number, number],
  t: TrajectorySpec,
  speedMmS: number,
): { lengthMm: number; durationS: number } {
  const start = pathStart(t);
  const lengthMm = Math.hypot(start[0] - pedal[0], start[1] - pedal[1], start[2] - pedal[2]);
  const peak = Math.min(speedMmS, Math.sqrt(APPROACH_ACCEL_MM_S2 * lengthMm));
  const durationS = peak > 0 ? peak / APPROACH_ACCEL_MM_S2 + lengthMm / peak : 0;
  return { lengthMm, durationS };
}
