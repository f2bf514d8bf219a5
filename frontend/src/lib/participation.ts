/**
 * The participation model's evaluation as the model page shows it: the metric columns in the
 * backend's table order (participation/evaluate.py METRICS), the rows read defensively from
 * the version's `evaluation` object (a JSON blob in the API schema), and the Fig. 11 series.
 */

/** One metric of an evaluation row: the cross-validated value and its confidence interval. */
export interface MetricInterval {
  value: number;
  low: number;
  high: number;
}

export interface EvaluationRow {
  model: string;
  subject: string;
  n_sessions: number;
  repeats: number;
  metrics: Record<string, MetricInterval>;
}

export interface MetricColumn {
  key: string;
  label: string;
  /** A share (shown as %), or an error in score points. */
  kind: "share" | "points";
}

export const METRIC_COLUMNS: readonly MetricColumn[] = [
  { key: "within_025", label: "within ±0.25", kind: "share" },
  { key: "within_05", label: "within ±0.5", kind: "share" },
  { key: "exact_rounded", label: "rounded exact", kind: "share" },
  { key: "within_1_rounded", label: "rounded within ±1", kind: "share" },
  { key: "mae", label: "MAE", kind: "points" },
  { key: "mae_rounded", label: "rounded MAE", kind: "points" },
];

function isInterval(value: unknown): value is MetricInterval {
  if (!value || typeof value !== "object") return false;
  const v = value as Record<string, unknown>;
  return typeof v.value === "number" && typeof v.low === "number" && typeof v.high === "number";
}

/** The rows of a version's `evaluation` (empty when it has none or it is malformed). */
export function evaluationRows(evaluation: Record<string, unknown> | null | undefined): EvaluationRow[] {
  const rows = evaluation?.rows;
  if (!Array.isArray(rows)) return [];
  const out: EvaluationRow[] = [];
  for (const raw of rows as unknown[]) {
    if (!raw || typeof raw !== "object") continue;
    const r = raw as Record<string, unknown>;
    if (typeof r.model !== "string") continue;
    const metrics: Record<string, MetricInterval> = {};
    for (const column of METRIC_COLUMNS) {
      const m = r[column.key];
      if (isInterval(m)) metrics[column.key] = m;
    }
    out.push({
      model: r.model,
      subject: typeof r.subject === "string" ? r.subject : "",
      n_sessions: typeof r.n_sessions === "number" ? r.n_sessions : 0,
      repeats: typeof r.repeats === "number" ? r.repeats : 0,
      metrics,
    });
  }
  return out;
}

/** The model descriptions of an evaluation (name → one line), if it has them. */
export function modelDescriptions(evaluation: Record<string, unknown> | null | undefined): Record<string, string> {
  const models = evaluation?.models;
  const out: Record<string, string> = {};
  if (!models || typeof models !== "object") return out;
  for (const [name, text] of Object.entries(models as Record<string, unknown>)) {
    if (typeof text === "string") out[name] = text;
  }
  return out;
}

/** The chosen model's error measured two ways: on the folds that chose it (optimistic) and by
 *  nested cross-validation (the choice made again inside every outer training fold). */
export interface SelectionEstimate {
  chosen: string;
  nonNestedMae: MetricInterval | null;
  nestedMae: MetricInterval | null;
  reason: string | null;
}

export function selectionEstimate(evaluation: Record<string, unknown> | null | undefined): SelectionEstimate | null {
  const raw = evaluation?.selection;
  if (!raw || typeof raw !== "object") return null;
  const s = raw as Record<string, unknown>;
  if (typeof s.chosen !== "string") return null;
  const mae = (part: unknown): MetricInterval | null => {
    if (!part || typeof part !== "object") return null;
    const m = (part as Record<string, unknown>).mae;
    return isInterval(m) ? m : null;
  };
  return {
    chosen: s.chosen,
    nonNestedMae: mae(s.non_nested),
    nestedMae: mae(s.nested),
    reason: typeof s.reason === "string" ? s.reason : null,
  };
}

/** "83 % [64–93]" for a share, "0.31 [0.22–0.40]" for points. */
export function metricText(metric: MetricInterval | undefined, kind: MetricColumn["kind"]): string {
  if (!metric) return "—";
  if (kind === "share") {
    const pct = (x: number) => Math.round(x * 100);
    return `${pct(metric.value)} % [${pct(metric.low)}–${pct(metric.high)}]`;
  }
  return `${metric.value.toFixed(2)} [${metric.low.toFixed(2)}–${metric.high.toFixed(2)}]`;
}

export interface PredictionPoint {
  session_id: number;
  started_at: string | null;
  predicted_score: number;
  actual_score: number | null;
}

/**
 * The predicted-against-actual series of Fig. 11: x is the session's number (1, 2, … in the
 * order of their start), actual is null where the questionnaire was not answered.
 */
export function fig11Series(points: readonly PredictionPoint[]): [number[], number[], (number | null)[]] {
  const ordered = points
    .slice()
    .sort((a, b) => (a.started_at ?? "").localeCompare(b.started_at ?? "") || a.session_id - b.session_id);
  return [
    ordered.map((_p, i) => i + 1),
    ordered.map((p) => p.predicted_score),
    ordered.map((p) => p.actual_score),
  ];
}
