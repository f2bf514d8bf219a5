/**
 * The participation model's suggestion in session setup: FPVC parameters for the subject's
 * next session in the chosen mode, aiming at score 3 (excitement), with the predicted score ±
 * its uncertainty beside the prediction for the parameters in the form.
 *
 * It is a suggestion only: nothing changes in the form until the therapist presses "Apply".
 * The recommendation is asked for only once the subject's model is trained (the backend
 * answers 409 before), so a subject without a model gets a plain note, not an error.
 */
import { api, type Schemas } from "../api/client";
import { num } from "../lib/format";
import { PARAM_FIELDS } from "../lib/params";
import { useApi } from "../lib/useApi";
import { ErrorNotice } from "./ErrorNotice";

type Recommendation = Schemas["RecommendationPublic"];

export interface RecommendationPanelProps {
  /** The subject chosen in the form ("" while none is). */
  subjectId: string;
  mode: "motomed" | "cpm";
  /** The form's parameter values (text, as typed), to show beside the suggested ones. */
  current: Record<string, string>;
  /** Put the suggested values into the form (the therapist pressed "Apply"). */
  onApply: (params: Record<string, unknown>) => void;
}

interface Loaded {
  state: "none" | "training" | "failed" | "ready";
  message: string;
  recommendation: Recommendation | null;
}

async function loadSuggestion(subjectId: number, mode: "motomed" | "cpm", signal: AbortSignal): Promise<Loaded> {
  const view = await api.get("/api/v1/subjects/{subject_id}/participation", { path: { subject_id: subjectId }, signal });
  const model = view.model;
  if (!model) return { state: "none", message: "", recommendation: null };
  if (model.status !== "ready") return { state: model.status, message: model.message, recommendation: null };
  const recommendation = await api.get("/api/v1/subjects/{subject_id}/recommendation", {
    path: { subject_id: subjectId },
    query: { mode },
    signal,
  });
  return { state: "ready", message: model.message, recommendation };
}

function same(a: string | undefined, b: unknown): boolean {
  return a !== undefined && a.trim() !== "" && typeof b === "number" && Math.abs(Number(a) - b) < 1e-9;
}

export function RecommendationPanel({ subjectId, mode, current, onApply }: RecommendationPanelProps) {
  const id = subjectId ? Number(subjectId) : null;
  const loaded = useApi(
    (signal) => (id === null ? Promise.resolve(null) : loadSuggestion(id, mode, signal)),
    [id, mode],
  );
  if (id === null) return null;
  const data = loaded.data;
  const rec = data?.recommendation ?? null;
  const shown = PARAM_FIELDS.filter((f) => rec && typeof rec.params[f.name] === "number");
  const applied = rec !== null && shown.every((f) => same(current[f.name], rec.params[f.name]));

  return (
    <aside class="card suggestion" aria-labelledby="suggestion-title" data-testid="recommendation">
      <div class="card-title">
        <h3 id="suggestion-title">
          <span class="badge suggestion-badge">Suggestion</span> from the participation model
        </h3>
        <a href={`/subjects/${id}/participation`}>Model page</a>
      </div>
      <ErrorNotice error={loaded.error} action="load the suggestion" />
      {loaded.loading && !data ? <p aria-busy="true">Loading the suggestion…</p> : null}
      {data?.state === "none" ? (
        <p class="empty">No participation model is trained for this subject yet: train one on the model page.</p>
      ) : null}
      {data?.state === "training" ? <p class="empty">The subject's model is training ({data.message}).</p> : null}
      {data?.state === "failed" ? <p class="empty">The subject's newest model failed to train: {data.message}</p> : null}
      {rec ? (
        <>
          <p>
            Predicted score <strong data-testid="suggestion-score">{num(rec.predicted_score, 2)} ± {num(rec.score_sd, 2)}</strong>{" "}
            (aim {num(rec.target, 0)}, excitement; {Math.round(rec.p_target * 100)} % chance of rounding to it), against{" "}
            {num(rec.current_predicted_score, 2)} for the subject's current parameters. Model {rec.model} v{rec.model_version},
            from {rec.n_sessions} answered sessions.
          </p>
          <table class="list compact" data-testid="suggestion-table">
            <thead>
              <tr><th scope="col">Parameter</th><th scope="col">In the form</th><th scope="col">Suggested</th></tr>
            </thead>
            <tbody>
              {shown.map((f) => (
                <tr class={same(current[f.name], rec.params[f.name]) ? undefined : "differs"}>
                  <th scope="row">{f.label}</th>
                  <td class="num">{current[f.name] || "—"} {f.unit}</td>
                  <td class="num">{String(rec.params[f.name])} {f.unit}</td>
                </tr>
              ))}
            </tbody>
          </table>
          <p class="muted">
            A suggestion for the therapist to judge, not a setting: searched only inside the range the subject's own
            sessions cover. Nothing changes until you apply it.
          </p>
          <button type="button" onClick={() => onApply(rec.params)} disabled={applied}>
            {applied ? "Suggested values are in the form" : "Apply the suggested values to the form"}
          </button>
        </>
      ) : null}
    </aside>
  );
}
