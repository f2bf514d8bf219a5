/**
 * The FPVC tangential-speed map (paper Eqs. 13–20, DESIGN.md §5), exactly as the controller
 * computes it (controller/fpvc.py `tangential_speed`), for the setup page's live plot.
 */

/** The parameters the map depends on (units in the names). */
export interface MapParams {
  f_i_n: number;
  k_l_mm_per_n_s: number;
  v_lm_mm_s: number;
  v_max_mm_s: number;
}

/** F_b = F_i + V_lm / k_l (Eq. 15), N: where the linear segment meets the parabola. */
export function linearThresholdN(p: MapParams): number {
  return p.f_i_n + p.v_lm_mm_s / p.k_l_mm_per_n_s;
}

/**
 * |V_t| for a contact force: 0 up to F_i, k_l(|F| − F_i) up to F_b, √(k_l V_lm (|F| − F_i))
 * beyond, capped at v_max. Input: MCF in N (either sign). Output: mm/s ≥ 0; NaN for a
 * non-finite force.
 */
export function tangentialSpeedMmS(mcfN: number, p: MapParams): number {
  if (!Number.isFinite(mcfN)) return Number.NaN;
  const excessN = Math.abs(mcfN) - p.f_i_n;
  if (excessN <= 0) return 0;
  let speed = p.k_l_mm_per_n_s * excessN;
  if (speed > p.v_lm_mm_s) speed = Math.sqrt(p.k_l_mm_per_n_s * p.v_lm_mm_s * excessN);
  return Math.min(speed, p.v_max_mm_s);
}

/** The map sampled on [0, maxForceN] in `n` steps: [forces N, speeds mm/s]. */
export function sampleMap(p: MapParams, maxForceN: number, n = 241): [number[], number[]] {
  const forces: number[] = [];
  const speeds: number[] = [];
  for (let i = 0; i < n; i++) {
    const f = (maxForceN * i) / (n - 1);
    forces.push(f);
    speeds.push(tangentialSpeedMmS(f, p));
  }
  return [forces, speeds];
}

/** The force at which the map first reaches `speedMmS` (mm/s), N, or null if it never does. */
export function forceForSpeedN(speedMmS: number, p: MapParams): number | null {
  if (speedMmS <= 0) return p.f_i_n;
  if (speedMmS > p.v_max_mm_s) return null;
  if (speedMmS <= p.v_lm_mm_s) return p.f_i_n + speedMmS / p.k_l_mm_per_n_s;
  return p.f_i_n + (speedMmS * speedMmS) / (p.k_l_mm_per_n_s * p.v_lm_mm_s);
}
