/**
 * A subject's progress over weeks, in clinical terms and printable (A4 portrait): the weekly
 * table of the sessions that trained (active minutes, cycles, cadence, mean power and work,
 * range of motion reached, ratings, effort features, tracking error), the trends of the weekly
 * values, and the sessions that did not train listed with the reason. The "trained" rule is the
 * backend's (backend/progress_rules.py, GET /subjects/{id}/progress).
 */
import { useMemo, useState } from "preact/hooks";
import type uPlot from "uplot";
import { api, type Schemas } from "../api/client";
import { Chart } from "../components/Chart";
import { ErrorNotice } from "../components/ErrorNotice";
import { MODE_LABEL, dateOnly, dateTime, num } from "../lib/format";
import { useApi } from "../lib/useApi";
import "./Progress.css";

type Figures = Schemas["ProgressFigures"];
type Week = Schemas["WeekProgress"];

/** A column head: the plain name, and the symbol and unit as its subtitle. */
function Head(props: { name: string; unit?: string }) {
  return (
    <th scope="col">
      {props.name}
      {props.unit ? <span class="field-symbol">{props.unit}</span> : null}
    </th>
  );
}

function range(low: number | null, high: number | null): string {
  return low === null || high === null ? "—" : `${num(low, 0)}…${num(high, 0)}°`;
}

function weekTime(week: Week): number {
  return Date.parse(`${week.week_start}T12:00:00Z`) / 1000;
}

export function ProgressPage({ subjectId }: { subjectId: number }) {
  const [from, setFrom] = useState("");
  const [to, setTo] = useState("");
  const subject = useApi(
    (signal) => api.get("/api/v1/subjects/{subject_id}", { path: { subject_id: subjectId }, signal }),
    [subjectId],
  );
  const progress = useApi(
    (signal) => api.get("/api/v1/subjects/{subject_id}/progress", {
      path: { subject_id: subjectId },
      query: { ...(from ? { from } : {}), ...(to ? { to } : {}) },
      signal,
    }),
    [subjectId, from, to],
  );

  const trend = useMemo(() => {
    const weeks = (progress.data?.weeks ?? []).filter((w) => w.figures.sessions > 0);
    const x = weeks.map(weekTime);
    const pick = (f: (figures: Figures) => number | null | undefined) => weeks.map((w) => f(w.figures) ?? null);
    return {
      count: weeks.length,
      time: [x, pick((f) => f.active_min), pick((f) => f.cycles)] as uPlot.AlignedData,
      output: [x, pick((f) => f.mean_power_w), pick((f) => f.cadence_rpm)] as uPlot.AlignedData,
      rom: [x, pick((f) => f.hip_max_deg), pick((f) => f.knee_max_deg)] as uPlot.AlignedData,
      ratings: [x, pick((f) => f.score), pick((f) => f.borg_cr10), pick((f) => f.pain_nrs)] as uPlot.AlignedData,
      effort: [x, pick((f) => f.mav_n), pick((f) => f.rms_n)] as uPlot.AlignedData,
      error: [x, pick((f) => f.rms_error_mm), pick((f) => f.zc)] as uPlot.AlignedData,
    };
  }, [progress.data]);

  const code = subject.data?.code ?? progress.data?.subject_code ?? `#${subjectId}`;
  const data = progress.data;
  const untrained = (data?.sessions ?? []).filter((s) => !s.trained);
  const total = data?.total;

  return (
    <main class="page progress-page">
      <div class="page-title">
        <h1>Progress of subject {code}</h1>
        <div class="actions no-print">
          <a class="button" href={`/subjects/${subjectId}`}>Back to the subject</a>
          <button type="button" class="primary" onClick={() => window.print()} data-testid="print">Print</button>
        </div>
      </div>
      <form class="card no-print progress-range" onSubmit={(e) => e.preventDefault()}>
        <label>From <input type="date" name="from" value={from} onChange={(e) => setFrom(e.currentTarget.value)} /></label>
        <label>To (including that day) <input type="date" name="to" value={to} onChange={(e) => setTo(e.currentTarget.value)} /></label>
        {from || to ? <button type="button" onClick={() => { setFrom(""); setTo(""); }}>Every session</button> : null}
      </form>
      <p class="print-only">{from || to ? `Sessions from ${from || "the first"} to ${to || "the last"}.` : "Every ended session."} Printed {dateTime(new Date().toISOString())}.</p>
      <ErrorNotice error={progress.error} action="load the progress" />
      {progress.loading && !data ? <p aria-busy="true">Loading the progress…</p> : null}
      {data ? (
        <>
          <p class="muted" data-testid="trained-rule">
            The figures and trends count the sessions that trained: at least {num(data.rule.min_active_s, 0)} s of active
            phase and {data.rule.min_cycles} completed cycle. Shorter sessions (a fault at the start, a session stopped
            before the active phase) would pull the trends toward figures that say nothing of the patient's progress:
            they are listed below, marked.
          </p>
          {data.sessions.length === 0 ? <p class="empty">No ended sessions in this range.</p> : null}
          {total && total.sessions > 0 ? (
            <section class="card">
              <h2>Over the whole range</h2>
              <dl class="facts" data-testid="progress-total">
                <div><dt>Sessions that trained</dt><dd>{total.sessions} of {data.sessions.length}</dd></div>
                <div><dt>Active time</dt><dd>{num(total.active_min, 0, "min")}</dd></div>
                <div><dt>Cycles</dt><dd>{total.cycles ?? "—"}</dd></div>
                <div><dt>Cadence</dt><dd>{num(total.cadence_rpm, 1, "rpm")}</dd></div>
                <div><dt>Mean power</dt><dd>{num(total.mean_power_w, 1, "W")}</dd></div>
                <div><dt>Work</dt><dd>{num(total.work_j === null ? null : total.work_j / 1000, 2, "kJ")}</dd></div>
                <div><dt>Hip range reached</dt><dd>{range(total.hip_min_deg, total.hip_max_deg)}</dd></div>
                <div><dt>Knee range reached</dt><dd>{range(total.knee_min_deg, total.knee_max_deg)}</dd></div>
              </dl>
            </section>
          ) : null}
          {data.weeks.length > 0 ? (
            <section>
              <h2>By week</h2>
              <table class="list progress-table" data-testid="progress-weeks">
                <caption class="sr-only">Training by ISO week</caption>
                <thead>
                  <tr>
                    <Head name="Week" unit="from Monday" /><Head name="Sessions" unit="trained (not)" />
                    <Head name="Active time" unit="min" /><Head name="Cycles" /><Head name="Cadence" unit="rpm" />
                    <Head name="Mean power" unit="W" /><Head name="Work" unit="kJ" />
                    <Head name="Hip range reached" unit="flexion, °" /><Head name="Knee range reached" unit="flexion, °" />
                  </tr>
                </thead>
                <tbody>
                  {data.weeks.map((w) => (
                    <tr key={w.week} data-testid={`week-${w.week}`}>
                      <td>{w.week}<span class="field-symbol">{dateOnly(w.week_start)}</span></td>
                      <td class="num">{w.figures.sessions}{w.untrained_sessions ? ` (${w.untrained_sessions})` : ""}</td>
                      <td class="num">{num(w.figures.active_min, 1)}</td>
                      <td class="num">{w.figures.cycles ?? "—"}</td>
                      <td class="num">{num(w.figures.cadence_rpm, 1)}</td>
                      <td class="num">{num(w.figures.mean_power_w, 1)}</td>
                      <td class="num">{num(w.figures.work_j === null ? null : w.figures.work_j / 1000, 2)}</td>
                      <td class="num">{range(w.figures.hip_min_deg, w.figures.hip_max_deg)}</td>
                      <td class="num">{range(w.figures.knee_min_deg, w.figures.knee_max_deg)}</td>
                    </tr>
                  ))}
                </tbody>
              </table>
              <table class="list progress-table" data-testid="progress-weeks-effort">
                <caption class="sr-only">Ratings and effort by ISO week (means over the sessions that trained)</caption>
                <thead>
                  <tr>
                    <Head name="Week" /><Head name="Feeling score" unit="1–5" /><Head name="Exertion" unit="Borg CR10, 0–10" />
                    <Head name="Pain" unit="0–10" /><Head name="Mean effort" unit="MAV, N" /><Head name="Effort RMS" unit="RMS, N" />
                    <Head name="Effort variance" unit="VAR, N²" /><Head name="Effort reversals" unit="ZC, count" />
                    <Head name="Distance from the path" unit="RMS error, mm" />
                  </tr>
                </thead>
                <tbody>
                  {data.weeks.map((w) => (
                    <tr key={w.week}>
                      <td>{w.week}</td>
                      <td class="num">{num(w.figures.score, 1)}</td>
                      <td class="num">{num(w.figures.borg_cr10, 1)}</td>
                      <td class="num">{num(w.figures.pain_nrs, 1)}</td>
                      <td class="num">{num(w.figures.mav_n, 1)}</td>
                      <td class="num">{num(w.figures.rms_n, 1)}</td>
                      <td class="num">{num(w.figures.var_n2, 0)}</td>
                      <td class="num">{num(w.figures.zc, 0)}</td>
                      <td class="num">{num(w.figures.rms_error_mm, 2)}</td>
                    </tr>
                  ))}
                </tbody>
              </table>
              <p class="muted">A week's ratings, effort and distance from the path are the means over its sessions that
                trained; its power is the work over the active time it was done in; its cadence the cycles over the active minutes.</p>
            </section>
          ) : null}
          {trend.count > 0 ? (
            <div class="chart-grid progress-charts" data-testid="progress-trends">
              <Chart title="Active time and cycles per week" xLabel="week" yLabel="minutes" y2Label="cycles" xTime data={trend.time}
                series={[{ label: "active time (min)", stroke: "#2563eb", points: true }, { label: "cycles", stroke: "#059669", points: true, scale: "y2" }]} height={180} />
              <Chart title="Mean power and cadence" xLabel="week" yLabel="W" y2Label="rpm" xTime data={trend.output}
                series={[{ label: "mean power (W)", stroke: "#ea580c", points: true }, { label: "cadence (rpm)", stroke: "#0891b2", points: true, scale: "y2" }]} height={180} />
              <Chart title="Most flexion reached" xLabel="week" yLabel="°" xTime data={trend.rom}
                series={[{ label: "hip (°)", stroke: "#7c3aed", points: true }, { label: "knee (°)", stroke: "#0d9488", points: true }]} height={180} />
              <Chart title="Feeling, exertion and pain" xLabel="week" yLabel="rating" xTime data={trend.ratings} yRange={[-0.5, 10.5]}
                series={[{ label: "feeling (1–5)", stroke: "#ea580c", points: true }, { label: "exertion (CR10)", stroke: "#b45309", points: true },
                  { label: "pain (0–10)", stroke: "#be123c", points: true, dash: [6, 4] }]} height={180} />
              <Chart title="Effort: MAV and RMS" xLabel="week" yLabel="N" xTime data={trend.effort}
                series={[{ label: "MAV (N)", stroke: "#2563eb", points: true }, { label: "RMS (N)", stroke: "#dc2626", points: true }]} height={180} />
              <Chart title="Distance from the path and effort reversals" xLabel="week" yLabel="mm" y2Label="ZC" xTime data={trend.error}
                series={[{ label: "RMS error (mm)", stroke: "#be123c", points: true }, { label: "ZC", stroke: "#059669", points: true, scale: "y2" }]} height={180} />
            </div>
          ) : null}
          {untrained.length > 0 ? (
            <section class="card untrained" data-testid="untrained-sessions">
              <h2>Sessions that did not train ({untrained.length})</h2>
              <p class="muted">Left out of the figures and trends above.</p>
              <table class="list">
                <thead><tr><th scope="col">Date</th><th scope="col">Mode</th><th scope="col">Status</th><th scope="col">Why left out</th><th scope="col" class="no-print">Open</th></tr></thead>
                <tbody>
                  {untrained.map((s) => (
                    <tr key={s.session_id} data-testid={`untrained-${s.session_id}`}>
                      <td>{dateTime(s.started_at)}</td>
                      <td>{MODE_LABEL[s.mode]}</td>
                      <td><span class={`status status-${s.status}`}>{s.status}</span>{s.synthetic ? " (simulated)" : ""}</td>
                      <td><span class="badge not-trained">not trained</span> {s.reason}</td>
                      <td class="no-print"><a href={`/sessions/${s.session_id}/report`}>Report</a></td>
                    </tr>
                  ))}
                </tbody>
              </table>
            </section>
          ) : null}
        </>
      ) : null}
    </main>
  );
}
