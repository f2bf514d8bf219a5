/** The FPVC parameters as the forms show them: labels, units, and the controller's presets. */

export const PARAM_FIELDS = [
  { name: "f_i_n", label: "Initial threshold F_i", unit: "N" },
  { name: "k_l_mm_per_n_s", label: "Linear slope k_l", unit: "mm/(N·s)" },
  { name: "v_lm_mm_s", label: "Max. linear velocity V_lm", unit: "mm/s" },
  { name: "k_n_per_s", label: "Normal coefficient k_n", unit: "1/s" },
  { name: "v_max_mm_s", label: "Speed cap", unit: "mm/s" },
] as const;

export const ADVANCED_PARAMS = [
  { name: "end_approach_s", label: "CPM end approach time", unit: "s" },
  { name: "actuator_lag_s", label: "Feed-forward lead time τ", unit: "s" },
] as const;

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
