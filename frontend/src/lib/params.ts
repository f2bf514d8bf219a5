/**
 * The FPVC parameters as the forms show them: a plain name for the therapist, the paper's
 * symbol and the unit as a subtitle, and a short explanation shown on hover or focus.
 */

export interface ParamField {
  name: string;
  /** The plain name, the field's label. */
  label: string;
  /** The paper's symbol (Eqs. 12–20), shown under the label with the unit. */
  symbol: string;
  unit: string;
  /** What the value does, in a sentence. */
  explain: string;
}

export const PARAM_FIELDS = [
  { name: "f_i_n", label: "Effort needed to start moving", symbol: "F_i", unit: "N",
    explain: "Below this push or pull the pedal stays still (the dead zone). Raise it to ask for more effort before the robot follows." },
  { name: "k_l_mm_per_n_s", label: "Speed gained per newton", symbol: "k_l", unit: "mm/(N·s)",
    explain: "How fast the pedal speeds up as the patient pushes harder, in the linear (green) band. Lower asks for more effort for the same speed." },
  { name: "v_lm_mm_s", label: "Top of the linear band", symbol: "V_lm", unit: "mm/s",
    explain: "Up to this pedal speed the speed grows in proportion to the effort; beyond it, more effort gains less and less speed." },
  { name: "k_n_per_s", label: "Pull back onto the path", symbol: "k_n", unit: "1/s",
    explain: "How firmly the robot steers the pedal back when it drifts off the planned path: higher corrects faster, but feels stiffer." },
  { name: "v_max_mm_s", label: "Highest pedal speed", symbol: "v_max", unit: "mm/s",
    explain: "The pedal never moves faster than this, however hard the patient pushes." },
] as const satisfies readonly ParamField[];

export const ADVANCED_PARAMS = [
  { name: "end_approach_s", label: "Slow-down before a CPM end", symbol: "t_end", unit: "s",
    explain: "In CPM, how long before the line's end the pedal starts slowing down, so that it arrives gently." },
  { name: "actuator_lag_s", label: "Drive lead time", symbol: "τ", unit: "s",
    explain: "How far ahead the feed-forward commands the drives, to make up for their lag (beyond the paper)." },
] as const satisfies readonly ParamField[];

export type ParamName = (typeof PARAM_FIELDS)[number]["name"] | (typeof ADVANCED_PARAMS)[number]["name"];

/**
 * The controller's presets (controller/fpvc.py PRESETS) as overrides of the schema's defaults:
 * "default" is the defaults (the paper's values read in cm), "paper-literal" the values as
 * printed, k_l 0.75 mm/(N·s) and V_lm 7 mm/s (DESIGN.md §5 on their units).
 */
export const PRESET_OVERRIDES: Record<string, Partial<Record<ParamName, number>>> = {
  default: {},
  "paper-literal": { f_i_n: 10, k_l_mm_per_n_s: 0.75, v_lm_mm_s: 7 },
};

export const PARAM_SHORT: Record<string, string> = {
  f_i_n: "F_i", k_l_mm_per_n_s: "k_l", v_lm_mm_s: "V_lm", k_n_per_s: "k_n", v_max_mm_s: "v_max",
  feedforward: "feed-forward", end_approach_s: "end approach", actuator_lag_s: "τ", feedforward_normal: "ff normal",
};

/** "F_i 10 → 12, k_l 7.5 → 5" for the fields that differ. */
export function changeText(before: Record<string, unknown>, after: Record<string, unknown>): string {
  const parts = Object.keys(after)
    .filter((k) => before[k] !== after[k])
    .map((k) => `${PARAM_SHORT[k] ?? k} ${String(before[k])} → ${String(after[k])}`);
  return parts.length ? parts.join(", ") : "no change";
}

/** A short label of a change for a chart marker: the new values, e.g. "F_i 12". */
export function changeLabel(before: Record<string, unknown>, after: Record<string, unknown>): string {
  const parts = Object.keys(after)
    .filter((k) => before[k] !== after[k])
    .map((k) => `${PARAM_SHORT[k] ?? k} ${String(after[k])}`);
  return parts.length ? parts.join(", ") : "parameters";
}
