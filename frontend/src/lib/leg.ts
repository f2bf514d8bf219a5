/**
 * The patient's leg in the sagittal plane (a port of controller/leg.py; docs/leg-model.md):
 * hip and knee flexion, degrees, for a pedal position (Y, Z) mm in the robot frame, the knee
 * always flexed (never hyperextended), and the path's extremes against the ROM limits.
 * The live page and the report derive the angles from the recorded pedal position and the
 * session's stored leg model — the same numbers the controller's supervisor computes.
 */
import type { YZ } from "./path";

export interface Leg {
  thigh_mm: number;
  calf_mm: number;
  hip_mm: [number, number];
  ankle_offset_mm: [number, number];
}

export interface Rom {
  hip_flexion_deg: number;
  hip_extension_deg: number;
  knee_flexion_deg: number;
  knee_extension_deg: number;
  margin_deg?: number;
}

/** The AAOS normal ranges (controller/leg.py), degrees. */
export const NORM_ROM: Rom = { hip_flexion_deg: 120, hip_extension_deg: 30, knee_flexion_deg: 135, knee_extension_deg: 0, margin_deg: 5 };

/** Winter's anthropometric ratios (fractions of body height) and the hip above the seat. */
export const THIGH_PER_HEIGHT = 0.245;
export const CALF_PER_HEIGHT = 0.246;
export const ANKLE_PER_HEIGHT = 0.039;
export const HIP_ABOVE_SEAT_PER_HEIGHT = 0.05;

const DEG = 180 / Math.PI;

function clamp(x: number): number {
  return x > 1 ? 1 : x < -1 ? -1 : x;
}

/** Hip and knee flexion, degrees (clamped out of reach, like estimate_angles). */
export function jointAngles(pedal: YZ, leg: Leg): { hip: number; knee: number; reachable: boolean } {
  const u = pedal[0] + leg.ankle_offset_mm[0] - leg.hip_mm[0];
  const w = pedal[1] + leg.ankle_offset_mm[1] - leg.hip_mm[1];
  const r2 = u * u + w * w;
  const r = Math.sqrt(r2);
  const t = leg.thigh_mm;
  const c = leg.calf_mm;
  const knee = 180 - Math.acos(clamp((t * t + c * c - r2) / (2 * t * c))) * DEG;
  const thigh = r > 0 ? Math.atan2(w, u) + Math.acos(clamp((t * t + r2 - c * c) / (2 * t * r))) : 0;
  let hip = thigh * DEG + 90;
  if (hip > 180) hip -= 360;
  return { hip, knee, reachable: r <= t + c && r >= Math.abs(t - c) && r > 0 };
}

/** The knee and the ankle, (Y, Z) mm, of the leg at a pedal position. */
export function legPoints(pedal: YZ, leg: Leg): { hip: YZ; knee: YZ; ankle: YZ } {
  const { hip, knee } = jointAngles(pedal, leg);
  const thigh = (hip - 90) / DEG;
  const calf = thigh - knee / DEG;
  const k: YZ = [leg.hip_mm[0] + leg.thigh_mm * Math.cos(thigh), leg.hip_mm[1] + leg.thigh_mm * Math.sin(thigh)];
  return { hip: leg.hip_mm, knee: k, ankle: [k[0] + leg.calf_mm * Math.cos(calf), k[1] + leg.calf_mm * Math.sin(calf)] };
}

export interface Extreme {
  what: "hip flexion" | "hip extension" | "knee flexion" | "knee extension";
  angle: number;
  limit: number;
  pedal: YZ;
  index: number;
  within: boolean;
}

/** The four extremes of a sampled path (most and least hip and knee flexion) against the limits. */
export function pathExtremes(ys: ArrayLike<number>, zs: ArrayLike<number>, leg: Leg, rom: Rom): Extreme[] {
  let hipMax = -Infinity, hipMin = Infinity, kneeMax = -Infinity, kneeMin = Infinity;
  let iHipMax = 0, iHipMin = 0, iKneeMax = 0, iKneeMin = 0;
  for (let i = 0; i < ys.length; i++) {
    const { hip, knee } = jointAngles([ys[i] as number, zs[i] as number], leg);
    if (hip > hipMax) { hipMax = hip; iHipMax = i; }
    if (hip < hipMin) { hipMin = hip; iHipMin = i; }
    if (knee > kneeMax) { kneeMax = knee; iKneeMax = i; }
    if (knee < kneeMin) { kneeMin = knee; iKneeMin = i; }
  }
  const at = (i: number): YZ => [ys[i] as number, zs[i] as number];
  return [
    { what: "hip flexion", angle: hipMax, limit: rom.hip_flexion_deg, pedal: at(iHipMax), index: iHipMax, within: hipMax <= rom.hip_flexion_deg },
    { what: "hip extension", angle: hipMin, limit: -rom.hip_extension_deg, pedal: at(iHipMin), index: iHipMin, within: hipMin >= -rom.hip_extension_deg },
    { what: "knee flexion", angle: kneeMax, limit: rom.knee_flexion_deg, pedal: at(iKneeMax), index: iKneeMax, within: kneeMax <= rom.knee_flexion_deg },
    { what: "knee extension", angle: kneeMin, limit: rom.knee_extension_deg, pedal: at(iKneeMin), index: iKneeMin, within: kneeMin >= rom.knee_extension_deg },
  ];
}

/** The default hip (Y, Z) mm of a patient of ``heightMm`` on a seat (controller/leg.py). */
export function defaultHip(heightMm: number, seat: { hip_y_mm: number; surface_z_mm: number }): [number, number] {
  return [seat.hip_y_mm, seat.surface_z_mm + HIP_ABOVE_SEAT_PER_HEIGHT * heightMm];
}

/** A session's stored leg (the API's LegSpec, optional fields filled with their defaults). */
export interface StoredLeg {
  thigh_mm: number;
  calf_mm: number;
  hip_mm: [number, number];
  ankle_offset_mm?: [number, number];
  rom?: Partial<Rom>;
}

export function fromStored(stored: StoredLeg): { leg: Leg; rom: Rom } {
  return {
    leg: { thigh_mm: stored.thigh_mm, calf_mm: stored.calf_mm, hip_mm: stored.hip_mm, ankle_offset_mm: stored.ankle_offset_mm ?? [0, 0] },
    rom: { ...NORM_ROM, ...Object.fromEntries(Object.entries(stored.rom ?? {}).filter(([, v]) => typeof v === "number")) },
  };
}

export interface GaitCurve {
  /** Bin centres, % of the cycle (path phase). */
  phasePct: number[];
  mean: (number | null)[];
  min: (number | null)[];
  max: (number | null)[];
}

/**
 * Hip and knee flexion over the cycle, as gait curves: every sample's angles (from its pedal
 * position) binned by its place along the path (``path_phase`` in [0, 1)), mean and range per
 * bin. Samples of the approach (program phase 3) and without a position are left out.
 */
export function gaitCurves(
  columns: Record<string, ArrayLike<number | null>>, leg: Leg, bins = 50,
): { hip: GaitCurve; knee: GaitCurve; cycles: number } {
  const ph = columns.path_phase ?? [];
  const ys = columns.pedal_y_mm ?? [];
  const zs = columns.pedal_z_mm ?? [];
  const program = columns.phase ?? [];
  const sums = { hip: new Array<number>(bins).fill(0), knee: new Array<number>(bins).fill(0) };
  const mins = { hip: new Array<number>(bins).fill(Infinity), knee: new Array<number>(bins).fill(Infinity) };
  const maxs = { hip: new Array<number>(bins).fill(-Infinity), knee: new Array<number>(bins).fill(-Infinity) };
  const counts = new Array<number>(bins).fill(0);
  let wraps = 0;
  let previous: number | null = null;
  for (let i = 0; i < ph.length; i++) {
    const p = ph[i], y = ys[i], z = zs[i];
    if (p == null || y == null || z == null || program[i] === 3) continue;
    if (previous !== null && Math.abs(p - previous) > 0.5) wraps += 1;
    previous = p;
    const b = Math.min(bins - 1, Math.max(0, Math.floor(p * bins)));
    const a = jointAngles([y, z], leg);
    counts[b] = (counts[b] as number) + 1;
    for (const [name, v] of [["hip", a.hip], ["knee", a.knee]] as const) {
      sums[name][b] = (sums[name][b] as number) + v;
      if (v < (mins[name][b] as number)) mins[name][b] = v;
      if (v > (maxs[name][b] as number)) maxs[name][b] = v;
    }
  }
  const phasePct = Array.from({ length: bins }, (_, b) => (100 * (b + 0.5)) / bins);
  const curve = (name: "hip" | "knee"): GaitCurve => ({
    phasePct,
    mean: counts.map((n, b) => (n ? (sums[name][b] as number) / n : null)),
    min: counts.map((n, b) => (n ? (mins[name][b] as number) : null)),
    max: counts.map((n, b) => (n ? (maxs[name][b] as number) : null)),
  });
  return { hip: curve("hip"), knee: curve("knee"), cycles: wraps };
}
