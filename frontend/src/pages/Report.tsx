/**
 * The session report, printable: the plan, the reference and actual path (paper Figs. 5A/6A),
 * the error over time (Figs. 5B/6B), force and velocity over time (Figs. 7–8), the MCF
 * features, the parameter-change timeline, the safety events, the questionnaire, and the CSV
 * and JSON exports. A segmented program lists its segments with their times and marks their
 * starts on the plots.
 */
import { useMemo, useRef } from "preact/hooks";
import type uPlot from "uplot";
import { api, apiUrl } from "../api/client";
import type { ParameterChange, SafetyEvent, Session, TrajectorySpec } from "../api/types";
import type { Schemas } from "../api/client";

type ProgramEvent = Schemas["ProgramEventsPublic"]["items"][number];
import { SessionMechanics } from "../components/SessionMechanics";
import { Chart, type Marker } from "../components/Chart";
import { ErrorNotice } from "../components/ErrorNotice";
import { JointCurves } from "../components/JointCurves";
import { SagittalView } from "../components/SagittalView";
import { canRunSessions, useAuth } from "../lib/auth";
import { DIRECTION_LABEL, MODE_LABEL, clock, dateTime, num } from "../lib/format";
import { PARAM_FIELDS, PARAM_SHORT, changeLabel, changeText } from "../lib/params";
import { summaryFigures, targetCadencePerMin } from "../lib/sessions";
import { useApi } from "../lib/useApi";
import { TRAINING_LABEL, plannedStarts, segmentName, segmentStartsFromTelemetry } from "../lib/segments";

const COLUMNS = ["t_s", "pedal_y_mm", "pedal_z_mm", "pedal_x_mm", "mcf_raw_n", "mcf_filtered_n", "v_t_mm_s", "error_mm", "cycles", "phase"];

interface ReportData {
  session: Session;
  summary: Record<string, unknown> | null;
  complete: boolean | null;
  checksum: string | null;
  columns: Record<string, (number | null)[]> | null;
  every: number;
  changes: ParameterChange[];
  safety: SafetyEvent[];
  /** Segment starts and direction changes (GET /sessions/{id}/events). */
  programEvents: ProgramEvent[];
  questionnaire: { feeling: string; score: number; comment?: string | null; answered_at: string } | null;
  legMm: { l1: number; l2: number };
}

async function loadReport(sessionId: number, signal: AbortSignal): Promise<ReportData> {
  const path = { session_id: sessionId };
  const session = await api.get("/api/v1/sessions/{session_id}", { path, signal });
  const [summary, telemetry, changes, safety, questionnaire, robot, programEvents] = await Promise.all([
    api.get("/api/v1/sessions/{session_id}/summary", { path, signal }),
    session.n_samples > 0
      ? api.get("/api/v1/sessions/{session_id}/telemetry", { path, query: { columns: COLUMNS }, signal })
      : Promise.resolve(null),
    api.get("/api/v1/sessions/{session_id}/parameter-changes", { path, query: { limit: 200 }, signal }),
    api.get("/api/v1/sessions/{session_id}/safety-events", { path, query: { limit: 200 }, signal }),
    session.has_questionnaire ? api.get("/api/v1/sessions/{session_id}/questionnaire", { path, signal }) : Promise.resolve(null),
    session.robot_id !== null ? api.get("/api/v1/robots/{robot_id}", { path: { robot_id: session.robot_id }, signal }) : Promise.resolve(null),
    api.get("/api/v1/sessions/{session_id}/events", { path, signal }),
  ]);
  const geometry = (robot?.device as { geometry?: Record<string, number> } | null | undefined)?.geometry;
  return {
    session,
    summary: summary.summary ?? null,
    complete: summary.telemetry_complete ?? null,
    checksum: summary.checksum ?? null,
    columns: (telemetry?.columns as Record<string, (number | null)[]> | undefined) ?? null,
    every: telemetry?.every ?? 1,
    changes: changes.items,
    safety: safety.items,
    programEvents: programEvents.items,
    questionnaire,
    // Without the robot's report, the default geometry of DESIGN.md §5.
    legMm: { l1: geometry?.l1_mm ?? 650, l2: geometry?.l2_mm ?? 450 },
  };
}

function actualSpeed(t: (number | null)[], x: (number | null)[], y: (number | null)[], z: (number | null)[]): (number | null)[] {
  const out: (number | null)[] = [null];
  for (let i = 1; i < t.length; i++) {
    const [t0, t1, x0, x1, y0, y1, z0, z1] = [t[i - 1], t[i], x[i - 1], x[i], y[i - 1], y[i], z[i - 1], z[i]];
    if (t0 == null || t1 == null || x0 == null || x1 == null || y0 == null || y1 == null || z0 == null || z1 == null || t1 <= t0) {
      out.push(null);
    } else {
      out.push(Math.hypot(x1 - x0, y1 - y0, z1 - z0) / (t1 - t0));
    }
  }
  return out;
}

export function ReportPage({ sessionId }: { sessionId: number }) {
  const { user } = useAuth();
  const report = useApi((signal) => loadReport(sessionId, signal), [sessionId]);
  const markers = useRef<Marker[]>([]);

  const plots = useMemo(() => {
    const d = report.data;
    if (!d?.columns) return null;
    const c = d.columns;
    const t = c.t_s ?? [];
    const desired = (c.v_t_mm_s ?? []).map((v) => (v === null ? null : Math.abs(v)));
    const speed = actualSpeed(t, c.pedal_x_mm ?? [], c.pedal_y_mm ?? [], c.pedal_z_mm ?? []);
    return {
      error: [t, c.error_mm ?? []] as uPlot.AlignedData,
      force: [t, c.mcf_raw_n ?? [], c.mcf_filtered_n ?? []] as uPlot.AlignedData,
      speed: [t, desired, speed] as uPlot.AlignedData,
      path: [c.pedal_y_mm ?? [], c.pedal_z_mm ?? []] as [number[], number[]],
    };
  }, [report.data]);

  if (report.error) return <main class="page"><ErrorNotice error={report.error} action="load the report" /></main>;
  const d = report.data;
  if (!d) return <main class="page"><p aria-busy="true">Loading the report…</p></main>;
  const s = d.session;
  markers.current = [
    ...d.changes.map((c) => ({ x: c.time_s, label: changeLabel(c.before, c.after), color: "#2563eb" })),
    ...d.safety.map((e) => ({ x: e.time_s, label: `⚠ ${e.kind}`, color: "#dc2626" })),
  ];
  const segments = s.segments ?? [];
  // The controller's segment events when stored; else the telemetry's end of the approach and
  // the planned times (sessions run before the events were stored).
  const segmentEvents = d.programEvents.filter((e) => e.type === "segment");
  const fromEvents = segmentEvents.length > 0;
  const segmentStarts = fromEvents
    ? segments.map((_, i) => segmentEvents.find((e) => e.type === "segment" && e.index === i)?.time_s ?? null)
    : d.columns ? segmentStartsFromTelemetry(d.columns.t_s ?? [], d.columns.phase ?? [], segments) : segments.map(() => null);
  for (const e of d.programEvents) {
    if (e.type === "direction") markers.current.push({ x: e.time_s, label: `⇄ ${DIRECTION_LABEL[e.direction] ?? e.direction}`, color: "#0891b2" });
  }
  segments.forEach((segment, i) => {
    const at = segmentStarts[i];
    if (at !== null && at !== undefined) markers.current.push({ x: at, label: `▸ ${i + 1}. ${segmentName(segment)}`, color: "#16a34a" });
  });
  const offsets = plannedStarts(segments);
  const f = summaryFigures(d.summary);
  const params = s.params_at_start as Record<string, unknown>;
  const device = d.legMm;

  return (
    <main class="page report">
      <div class="page-title">
        <h1>Session report {s.id} · {s.subject_code}</h1>
        <div class="actions no-print">
          <a class="button" href={apiUrl("/api/v1/sessions/{session_id}/export.csv", { path: { session_id: s.id } })} download data-testid="export-csv">
            Download CSV (telemetry)
          </a>
          <a class="button" href={apiUrl("/api/v1/sessions/{session_id}/export.json", { path: { session_id: s.id } })} download data-testid="export-json">
            Download JSON (record)
          </a>
          {canRunSessions(user) && !s.has_questionnaire && (s.status === "completed" || s.status === "aborted") ? (
            <a class="button" href={`/sessions/${s.id}/questionnaire`}>Answer the questionnaire</a>
          ) : null}
          <button type="button" onClick={() => window.print()}>Print</button>
        </div>
      </div>
      <section class="card">
        <dl class="facts">
          <div><dt>Status</dt><dd><span class={`status status-${s.status}`}>{s.status}</span>{s.synthetic ? " (simulated)" : ""}</dd></div>
          <div><dt>Mode</dt><dd>{MODE_LABEL[s.mode]}{s.direction ? `, ${DIRECTION_LABEL[s.direction]}` : ""}</dd></div>
          <div><dt>Robot</dt><dd>{s.robot_name ?? "—"}</dd></div>
          <div><dt>Started</dt><dd>{dateTime(s.started_at)}</dd></div>
          <div><dt>Ended</dt><dd>{dateTime(s.ended_at)}</dd></div>
          <div><dt>Target</dt><dd>{s.duration_target_s ? clock(s.duration_target_s) : "—"}{s.cycle_target ? ` · ${s.cycle_target} cycles` : ""} · {num(targetCadencePerMin(s), 1)} rpm (cycles per minute)</dd></div>
          <div><dt>Parameters at start</dt><dd>{PARAM_FIELDS.map((p) => `${PARAM_SHORT[p.name] ?? p.name} ${String(params[p.name])} ${p.unit}`).join(" · ")}{params.feedforward ? " · feed-forward on" : ""}</dd></div>
          <div><dt>Telemetry</dt><dd>{s.n_samples} samples{d.complete === true ? " · complete" : d.complete === false ? " · INCOMPLETE" : ""}{d.checksum ? ` · checksum ${d.checksum.slice(0, 12)}…` : ""}</dd></div>
        </dl>
        {f.reason ? <p>Ended: {f.reason}</p> : null}
      </section>

      {segments.length > 0 ? (
        <section>
          <h2>Program segments</h2>
          <table class="list" data-testid="report-segments">
            <thead><tr><th scope="col">#</th><th scope="col">Training</th><th scope="col">Label</th><th scope="col">Direction</th>
              <th scope="col">Planned time</th><th scope="col">Planned from – to</th><th scope="col">Began at (session time)</th></tr></thead>
            <tbody>{segments.map((segment, i) => {
              const from = offsets[i] ?? 0;
              const at = segmentStarts[i];
              return (
                <tr>
                  <td>{i + 1}</td><td>{TRAINING_LABEL[segment.training]}</td><td>{segment.label || "—"}</td>
                  <td>{segment.direction ? DIRECTION_LABEL[segment.direction] : "as before"}</td>
                  <td>{clock(segment.duration_s)}</td><td>{clock(from)} – {clock(from + segment.duration_s)}</td>
                  <td>{at !== null && at !== undefined ? num(at, 1, "s") : "did not run"}</td>
                </tr>
              );
            })}</tbody>
          </table>
          <p class="muted">Planned times count from the end of the approach; {fromEvents
            ? "“began at” is when the controller reported the segment's start."
            : "“began at” is the first segment's start in the telemetry plus the planned running times before it (a pause moves the later starts on)."}</p>
        </section>
      ) : null}

      <SessionMechanics sessionId={s.id} />
      <h2>Features (filtered MCF, active phase)</h2>
      <table class="list features" data-testid="features">
        <thead><tr><th scope="col">MAV</th><th scope="col">RMS</th><th scope="col">VAR</th><th scope="col">VAR (mean removed)</th><th scope="col">ZC</th>
          <th scope="col">Duration</th><th scope="col">Cycles</th><th scope="col">Cadence</th><th scope="col">Mean speed</th><th scope="col">RMS error</th><th scope="col">Distance</th></tr></thead>
        <tbody><tr>
          <td>{num(f.mav_n, 2, "N")}</td><td>{num(f.rms_n, 2, "N")}</td><td>{num(f.var_n2, 1, "N²")}</td><td>{num(f.var_mean_removed_n2, 1, "N²")}</td>
          <td>{f.zc ?? "—"}</td><td>{num(f.duration_s, 1, "s")}</td><td>{f.cycles ?? "—"}</td><td>{num(f.cadence_per_min, 2, "rpm")}</td>
          <td>{num(f.mean_speed_mm_s, 1, "mm/s")}</td><td>{num(f.rms_error_mm, 2, "mm")}</td><td>{num(f.distance_mm !== null ? f.distance_mm / 1000 : null, 2, "m")}</td>
        </tr></tbody>
      </table>
      {d.summary === null ? <p class="muted">The robot's end-of-session summary has not arrived (yet).</p> : null}

      {plots ? (
        <div class="report-plots">
          <figure class="card">
            <SagittalView trajectory={s.trajectory as TrajectorySpec} direction={s.direction} thighMm={device.l1} calfMm={device.l2}
              actual={plots.path} height={360} label="Reference path (dashed blue) and actual pedal path (red) in the sagittal plane" />
            <figcaption>Reference (dashed) and actual path (red), to scale (cf. paper Fig. {s.mode === "motomed" ? "5A" : "6A"}).</figcaption>
          </figure>
          <Chart title={`Trajectory error (cf. Fig. ${s.mode === "motomed" ? "5B" : "6B"})`} xLabel="time (s)" yLabel="mm" data={plots.error} markers={markers}
            series={[{ label: "signed error (mm)", stroke: "#7c3aed" }]} height={230} testId="report-error" />
          <Chart title={`Contact force (cf. Fig. ${s.mode === "motomed" ? "7" : "8"})`} xLabel="time (s)" yLabel="N" data={plots.force} markers={markers}
            series={[{ label: "raw (N)", stroke: "#9ca3af", width: 1 }, { label: "filtered (N)", stroke: "#dc2626" }]} height={230} testId="report-force" />
          <Chart title={`Velocity (cf. Fig. ${s.mode === "motomed" ? "7" : "8"})`} xLabel="time (s)" yLabel="mm/s" data={plots.speed} markers={markers}
            series={[{ label: "desired |V_t| (mm/s)", stroke: "#2563eb" }, { label: "actual (mm/s)", stroke: "#059669" }]} height={230} testId="report-speed" />
          <JointCurves session={s} />
          {d.every > 1 ? <p class="muted">Plots show every {d.every}th sample; the CSV has all of them.</p> : null}
        </div>
      ) : <p class="empty">No telemetry is stored for this session.</p>}

      <h2>Parameter changes</h2>
      {d.changes.length === 0 ? <p class="empty">None.</p> : (
        <table class="list" data-testid="report-changes">
          <thead><tr><th scope="col">Time</th><th scope="col">Change</th><th scope="col">Source</th><th scope="col">Stored</th></tr></thead>
          <tbody>{d.changes.map((c) => <tr><td>{num(c.time_s, 1, "s")}</td><td>{changeText(c.before, c.after)}</td><td>{c.source}</td><td>{dateTime(c.created_at)}</td></tr>)}</tbody>
        </table>
      )}
      <h2>Safety events</h2>
      {d.safety.length === 0 ? <p class="empty">None.</p> : (
        <table class="list" data-testid="report-safety">
          <thead><tr><th scope="col">Time</th><th scope="col">Kind</th><th scope="col">Cause</th><th scope="col">Value</th><th scope="col">Threshold</th></tr></thead>
          <tbody>{d.safety.map((e) => <tr><td>{num(e.time_s, 2, "s")}</td><td><strong>{e.text.title}</strong><br />{e.text.happened}<br /><small>{e.kind}</small></td><td>{e.message}</td><td>{num(e.value, 1)}</td><td>{num(e.threshold, 1)}</td></tr>)}</tbody>
        </table>
      )}
      <h2>Questionnaire</h2>
      {d.questionnaire ? (
        <p data-testid="report-questionnaire">
          <strong>{d.questionnaire.feeling}</strong> (score {d.questionnaire.score}){d.questionnaire.comment ? ` — “${d.questionnaire.comment}”` : ""}
          <span class="muted"> · {dateTime(d.questionnaire.answered_at)}</span>
        </p>
      ) : <p class="empty">Not answered.</p>}
    </main>
  );
}
