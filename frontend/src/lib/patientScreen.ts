/**
 * What the patient's screen shows, from the session's plan and its live samples: where the
 * patient's effort (|MCF|) stands against the FPVC map's bands (paper Eq. 20, lib/fpvc.ts), the
 * cadence against its target, and the words that go with them.
 *
 * Bands of |F|: below F_i the pedal does not move (the dead zone); from F_i to F_b the speed
 * grows in proportion to the effort (the linear band — the green target); above F_b it grows
 * ever more slowly (more effort buys little); from the spasm threshold on the robot stops and
 * holds (a spasm).
 */
import { linearThresholdN, type MapParams } from "./fpvc";

export type EffortZone = "rest" | "green" | "strong" | "spasm";

export interface Bands {
  /** F_i, N: the dead zone ends here. */
  startN: number;
  /** F_b = F_i + V_lm / k_l, N: the linear (green) band ends here. */
  greenEndN: number;
  /** The spasm threshold, N (null: not known). */
  spasmN: number | null;
  /** The scale's top, N. */
  topN: number;
}

/**
 * Where each band boundary sits on the bar, 0–1. The bar is a piecewise-linear scale, not a
 * force axis: the green band gets the middle 40 % so that the target is large whatever the
 * parameters (a spasm threshold of 80 N beside F_b = 19 N would leave it a sliver).
 */
export const BAR = { start: 0.2, greenEnd: 0.6, spasm: 0.9 } as const;

export function bandsOf(params: MapParams, spasmThresholdN: number | null): Bands {
  const greenEndN = linearThresholdN(params);
  const spasmN = spasmThresholdN !== null && Number.isFinite(spasmThresholdN) && spasmThresholdN > greenEndN ? spasmThresholdN : null;
  const topN = spasmN !== null ? spasmN * 1.15 : greenEndN * 2;
  return { startN: params.f_i_n, greenEndN, spasmN, topN };
}

/** Which band an effort of `forceN` (either sign) falls in; null for no reading. */
export function effortZone(forceN: number | null, bands: Bands): EffortZone | null {
  if (forceN === null || !Number.isFinite(forceN)) return null;
  const f = Math.abs(forceN);
  if (bands.spasmN !== null && f >= bands.spasmN) return "spasm";
  if (f <= bands.startN) return "rest";
  if (f <= bands.greenEndN) return "green";
  return "strong";
}

/** Where `forceN` (either sign) sits on the bar, 0–1 (clamped), on the scale of :data:`BAR`. */
export function scalePosition(forceN: number, bands: Bands): number {
  const f = Math.abs(forceN);
  const strongEndN = bands.spasmN ?? bands.topN;
  const strongEnd = bands.spasmN !== null ? BAR.spasm : 1;
  const knots: [number, number][] = [[0, 0], [bands.startN, BAR.start], [bands.greenEndN, BAR.greenEnd], [strongEndN, strongEnd], [bands.topN, 1]];
  for (let i = 1; i < knots.length; i++) {
    const [f0, x0] = knots[i - 1] as [number, number];
    const [f1, x1] = knots[i] as [number, number];
    if (f <= f1) return f1 > f0 ? x0 + ((f - f0) / (f1 - f0)) * (x1 - x0) : x1;
  }
  return 1;
}

/** The encouragement for each band, in the patient's words. */
export const ZONE_TEXT: Record<EffortZone, string> = {
  rest: "Push a little to get the pedal moving",
  green: "Well done — keep the marker in the green band",
  strong: "A little gentler — back into the green band",
  spasm: "Relax — the robot waits for you",
};

/**
 * Cycles per minute over the newest `windowS` seconds of (time s, cycle count) samples; from
 * the start while the session is younger than the window. Null until there is a span to use.
 */
export function cadenceRpm(times: number[], cycles: number[], windowS = 20): number | null {
  const n = Math.min(times.length, cycles.length);
  if (n < 2) return null;
  const tEnd = times[n - 1] as number;
  const cEnd = cycles[n - 1] as number;
  let i = n - 1;
  while (i > 0 && (times[i - 1] as number) >= tEnd - windowS) i--;
  const span = tEnd - (times[i] as number);
  if (span >= windowS / 2) return ((cEnd - (cycles[i] as number)) * 60) / span;
  return tEnd > 0 && cEnd > 0 ? (cEnd * 60) / tEnd : null;
}

/** How the cadence compares with its target: within ±15 % is on target (as the live page). */
export function cadenceVerdict(rpm: number | null, targetRpm: number): "slow" | "ok" | "fast" | null {
  if (rpm === null) return null;
  if (rpm < 0.85 * targetRpm) return "slow";
  if (rpm > 1.15 * targetRpm) return "fast";
  return "ok";
}
