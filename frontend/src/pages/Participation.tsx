/**
 * The participation model of one subject (`/subjects/:id/participation`) or of every subject
 * pooled (`/participation`): the newest version with its training status and progress, a
 * "Train now" button (admin, therapist), the cross-validated metrics of PSO-BP and every
 * baseline with the chosen model marked, and the predicted against the answered score of every
 * completed session (the paper's Fig. 11).
 *
 * While a version trains, the page polls the version every second until it is ready or failed.
 */
import { useEffect, useMemo, useState } from "preact/hooks";
import type uPlot from "uplot";
import { api, type Schemas } from "../api/client";
import { Chart } from "../components/Chart";
import { ErrorNotice } from "../components/ErrorNotice";
import { canRunSessions, useAuth } from "../lib/auth";
import { MODE_LABEL, dateTime, num } from "../lib/format";
import {
  METRIC_COLUMNS,
  evaluationRows,
  fig11Series,
  metricText,
  modelDescriptions,
  selectionEstimate,
} from "../lib/participation";
import { useAction, useApi } from "../lib/useApi";

type ParticipationView = Schemas["ParticipationPublic"];
type ModelVersion = Schemas["ParticipationModelPublic"];

const POLL_MS = 1000;

function load(subjectId: number | null, signal: AbortSignal): Promise<ParticipationView> {
  if (subjectId === null) return api.get("/api/v1/participation/pooled", { signal });
  return api.get("/api/v1/subjects/{subject_id}/participation", { path: { subject_id: subjectId }, signal });
}

function StatusCard({ model }: { model: ModelVersion }) {
  const pct = Math.round(model.progress * 100);
  return (
    <dl class="facts" data-testid="model-status">
      <div><dt>Version</dt><dd data-testid="model-version">v{model.version}</dd></div>
      <div>
        <dt>Status</dt>
        <dd><span class={`badge model-${model.status}`} data-testid="model-state">{model.status}</span></dd>
      </div>
      <div><dt>Chosen model</dt><dd data-testid="chosen-model">{model.chosen_model ?? "—"}</dd></div>
      <div><dt>Sessions learnt from</dt><dd>{model.n_sessions || "—"}</dd></div>
      <div><dt>Simulated sessions</dt><dd>{model.include_synthetic ? "included" : "excluded"}</dd></div>
      <div><dt>Requested</dt><dd>{dateTime(model.created_at)}</dd></div>
      <div><dt>Finished</dt><dd>{dateTime(model.finished_at)}</dd></div>
      <div class="wide">
        <dt>Progress</dt>
        <dd>
          {model.status === "training" ? (
            <progress max={100} value={pct} aria-label="Training progress">{pct} %</progress>
          ) : null}{" "}
          <span data-testid="model-message">{model.status === "training" ? `${pct} % · ` : ""}{model.message || "—"}</span>
        </dd>
      </div>
    </dl>
  );
}

function MetricsTable({ model }: { model: ModelVersion }) {
  const rows = evaluationRows(model.evaluation);
  const descriptions = modelDescriptions(model.evaluation);
  if (rows.length === 0) return <p class="empty">No evaluation yet.</p>;
  const first = rows[0];
  return (
    <>
      <div class="table-scroll">
        <table class="list metrics" data-testid="metrics-table">
          <caption class="sr-only">Cross-validated accuracy of every model</caption>
          <thead>
            <tr>
              <th scope="col">Model</th>
              <th scope="col">Sessions</th>
              {METRIC_COLUMNS.map((c) => <th scope="col">{c.label}</th>)}
            </tr>
          </thead>
          <tbody>
            {rows.map((row) => {
              const chosen = row.model === model.chosen_model;
              return (
                <tr class={chosen ? "chosen" : undefined} data-model={row.model} aria-current={chosen ? "true" : undefined}>
                  <th scope="row" title={descriptions[row.model]}>
                    {row.model}
                    {chosen ? <> <span class="badge chosen-badge">chosen</span></> : null}
                  </th>
                  <td>{row.n_sessions}</td>
                  {METRIC_COLUMNS.map((c) => <td class="num">{metricText(row.metrics[c.key], c.kind)}</td>)}
                </tr>
              );
            })}
          </tbody>
        </table>
      </div>
      <p class="muted">
        Repeated {first?.repeats ?? "—"}× 3-fold cross-validation: every figure is on sessions the model did not learn
        from, with its 95 % interval in brackets (Wilson for shares, bootstrap over sessions for MAE). The chosen
        model has the lowest MAE. The paper (Tian et al. 2024, Fig. 11) reports 60–80 % within ±0.25 and 100 % within
        ±0.5 on 10 test tasks per subject.
      </p>
      <SelectionNote model={model} />
    </>
  );
}

function SelectionNote({ model }: { model: ModelVersion }) {
  const selection = selectionEstimate(model.evaluation);
  if (!selection) return null;
  return (
    <p data-testid="selection-estimate">
      <strong>Expected error of the chosen model on new sessions:</strong>{" "}
      {selection.nestedMae ? (
        <>
          MAE <span data-testid="nested-mae">{metricText(selection.nestedMae, "points")}</span> by nested
          cross-validation (the choice made again inside every training part, tested on sessions it never saw);
          on the folds that chose it, {metricText(selection.nonNestedMae ?? undefined, "points")}, which flatters it.
        </>
      ) : (
        <>not measured — {selection.reason ?? "no nested cross-validation"}.</>
      )}
    </p>
  );
}

function Fig11({ view }: { view: ParticipationView }) {
  const data = useMemo(() => fig11Series(view.predictions) as unknown as uPlot.AlignedData, [view.predictions]);
  const answered = view.predictions.filter((p) => p.actual_score !== null).length;
  if (view.predictions.length === 0) return <p class="empty">No predictions yet.</p>;
  return (
    <figure class="card">
      <Chart
        title="Predicted against actual participation score"
        xLabel="session"
        yLabel="score (1–5)"
        yRange={[0.5, 5.5]}
        data={data}
        testId="fig11-chart"
        series={[
          { label: "predicted", stroke: "#2563eb", points: true },
          { label: "actual (questionnaire)", stroke: "#ea580c", points: true, dash: [5, 4] },
        ]}
        height={260}
      />
      <figcaption>
        {view.predictions.length} completed sessions in order ({answered} answered). The chosen model, refitted on all
        answered sessions, predicts each one — so this shows the fit, not a test; the table above is the test.
      </figcaption>
    </figure>
  );
}

function PredictionsTable({ view }: { view: ParticipationView }) {
  if (view.predictions.length === 0) return null;
  return (
    <details>
      <summary>Every session's prediction</summary>
      <div class="table-scroll">
        <table class="list" data-testid="predictions-table">
          <thead>
            <tr>
              <th scope="col">Session</th>
              <th scope="col">Started</th>
              <th scope="col">Mode</th>
              <th scope="col">Predicted</th>
              <th scope="col">Rounded</th>
              <th scope="col">Actual</th>
              <th scope="col">Learnt from</th>
            </tr>
          </thead>
          <tbody>
            {view.predictions.map((p) => (
              <tr>
                <td><a href={`/sessions/${p.session_id}/report`}>#{p.session_id}</a></td>
                <td>{dateTime(p.started_at)}</td>
                <td>{MODE_LABEL[p.mode] ?? p.mode}</td>
                <td class="num">{num(p.predicted_score, 2)}</td>
                <td class="num">{p.predicted_rounded}</td>
                <td class="num">{p.actual_score ?? "not answered"}</td>
                <td>{p.in_training ? "yes" : "no"}</td>
              </tr>
            ))}
          </tbody>
        </table>
      </div>
    </details>
  );
}

/** The model page; `subjectId` null is the pooled model. */
export function ParticipationPage({ subjectId }: { subjectId: number | null }) {
  const { user } = useAuth();
  const subject = useApi(
    (signal) =>
      subjectId === null
        ? Promise.resolve(null)
        : api.get("/api/v1/subjects/{subject_id}", { path: { subject_id: subjectId }, signal }),
    [subjectId],
  );
  const view = useApi((signal) => load(subjectId, signal), [subjectId]);
  const train = useAction();
  const [includeSynthetic, setIncludeSynthetic] = useState(true);
  const model = view.data?.model ?? null;
  const training = model?.status === "training";

  useEffect(() => {
    if (!training) return;
    const timer = window.setTimeout(view.reload, POLL_MS);
    return () => window.clearTimeout(timer);
  }, [training, view.data]);

  const startTraining = () =>
    void train.run(async () => {
      const body = { include_synthetic: includeSynthetic };
      if (subjectId === null) await api.post("/api/v1/participation/pooled", { body });
      else await api.post("/api/v1/subjects/{subject_id}/participation", { path: { subject_id: subjectId }, body });
      view.reload();
    });

  const title = subjectId === null ? "Pooled participation model" : `Participation model · ${subject.data?.code ?? "…"}`;

  return (
    <main class="page">
      <div class="page-title">
        <h1>{title}</h1>
        <div class="actions">
          {subjectId === null ? null : <a class="button" href={`/subjects/${subjectId}`}>Back to the subject</a>}
          {subjectId === null ? null : <a class="button" href="/participation">Pooled model</a>}
        </div>
      </div>
      <p class="muted">
        {subjectId === null
          ? "One model over every subject's completed sessions."
          : "A model of this subject's own completed sessions."}{" "}
        It predicts the questionnaire score (1 bored … 5 overwhelmed) from the session's MCF features (MAV, RMS, VAR, ZC)
        and FPVC parameters, as in Tian et al. (2024).
      </p>
      <ErrorNotice error={subject.error} action="load the subject" />
      <ErrorNotice error={view.error} action="load the participation model" />

      <section class="card">
        <div class="card-title">
          <h2>Version</h2>
          {canRunSessions(user) ? (
            <div class="actions">
              <label class="choice">
                <input type="checkbox" checked={includeSynthetic}
                  onChange={(e) => setIncludeSynthetic((e.currentTarget as HTMLInputElement).checked)} />
                Learn from simulated sessions too
              </label>
              <button type="button" class="primary" onClick={startTraining} disabled={train.busy || training}>
                {training ? "Training…" : train.busy ? "Starting…" : "Train now"}
              </button>
            </div>
          ) : null}
        </div>
        <ErrorNotice error={train.error} action="start training" />
        {view.data && !model ? <p class="empty" data-testid="model-none">Never trained: no version yet.</p> : null}
        {model ? <StatusCard model={model} /> : null}
      </section>

      {model && model.status === "ready" && view.data ? (
        <>
          <h2>Accuracy of every model</h2>
          <MetricsTable model={model} />
          <h2>Predicted against actual</h2>
          <Fig11 view={view.data} />
          <PredictionsTable view={view.data} />
        </>
      ) : null}
    </main>
  );
}
