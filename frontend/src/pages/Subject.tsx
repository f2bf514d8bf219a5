/**
 * One subject: the record, the identifying details on request (audited), and the history —
 * every session over time with the trends of the MCF features (MAV, RMS, VAR, ZC), the
 * questionnaire scores, the Borg CR10 exertion and pain ratings, the cadence and the tracking
 * error. The trends are drawn from the sessions that trained only (the backend's rule, read
 * from GET /subjects/{id}/progress); the others are listed below the charts with the reason.
 */
import { useMemo, useState } from "preact/hooks";
import type uPlot from "uplot";
import { api, apiUrl } from "../api/client";
import type { Questionnaire, Session, SessionSummary } from "../api/types";
import { CareTeamCard } from "../components/CareTeam";
import { Chart } from "../components/Chart";
import { ErrorNotice } from "../components/ErrorNotice";
import { canRunSessions, useAuth } from "../lib/auth";
import { MODE_LABEL, dateTime, num } from "../lib/format";
import { navigate } from "../lib/router";
import { isLive, summaryFigures, type SummaryFigures } from "../lib/sessions";
import { useAction, useApi } from "../lib/useApi";

const HISTORY_LIMIT = 200;

interface HistoryRow {
  session: Session;
  figures: SummaryFigures;
  questionnaire: Questionnaire | null;
}

async function loadHistory(subjectId: number, signal: AbortSignal): Promise<HistoryRow[]> {
  const sessions = await api.get("/api/v1/sessions", {
    query: { subject_id: subjectId, limit: HISTORY_LIMIT },
    signal,
  });
  return Promise.all(
    sessions.items.map(async (session) => {
      let summary: SessionSummary | null = null;
      let questionnaire: Questionnaire | null = null;
      if (session.has_summary) {
        summary = await api.get("/api/v1/sessions/{session_id}/summary", { path: { session_id: session.id }, signal });
      }
      if (session.has_questionnaire) {
        questionnaire = await api.get("/api/v1/sessions/{session_id}/questionnaire", {
          path: { session_id: session.id },
          signal,
        });
      }
      return { session, figures: summaryFigures(summary?.summary), questionnaire };
    }),
  );
}

function sessionTime(session: Session): number {
  return Date.parse(session.started_at ?? session.created_at) / 1000;
}

export function SubjectPage({ subjectId }: { subjectId: number }) {
  const { user } = useAuth();
  const subject = useApi(
    (signal) => api.get("/api/v1/subjects/{subject_id}", { path: { subject_id: subjectId }, signal }),
    [subjectId],
  );
  const history = useApi((signal) => loadHistory(subjectId, signal), [subjectId]);
  const progress = useApi(
    (signal) => api.get("/api/v1/subjects/{subject_id}/progress", { path: { subject_id: subjectId }, signal }),
    [subjectId],
  );
  const identity = useAction();
  const [shownIdentity, setShownIdentity] = useState<{ full_name: string; date_of_birth: string | null; contact: string | null } | null>(null);

  /** Why each ended session that did not train is left out of the trends, by session id. */
  const leftOut = useMemo(
    () => new Map((progress.data?.sessions ?? []).filter((p) => !p.trained).map((p) => [p.session_id, p.reason ?? "did not train"])),
    [progress.data],
  );
  const trend = useMemo(() => {
    // Until the classification is known no trend is drawn: never one pulled by a session that did not train.
    const trained = new Set((progress.data?.sessions ?? []).filter((p) => p.trained).map((p) => p.session_id));
    const all = (history.data ?? []).filter((row) => row.session.has_summary).slice().reverse();
    const rows = all.filter((row) => trained.has(row.session.id));
    const x = rows.map((row) => sessionTime(row.session));
    const pick = (f: (row: HistoryRow) => number | null) => rows.map((row) => f(row) ?? null);
    return {
      count: rows.length,
      features: [x, pick((r) => r.figures.mav_n), pick((r) => r.figures.rms_n)] as uPlot.AlignedData,
      variance: [x, pick((r) => r.figures.var_n2), pick((r) => r.figures.zc)] as uPlot.AlignedData,
      score: [x, pick((r) => r.questionnaire?.score ?? null)] as uPlot.AlignedData,
      ratings: [x, pick((r) => r.questionnaire?.borg_cr10 ?? null), pick((r) => r.questionnaire?.pain_nrs ?? null)] as uPlot.AlignedData,
      rated: rows.some((r) => r.questionnaire?.borg_cr10 != null || r.questionnaire?.pain_nrs != null),
      cadence: [x, pick((r) => r.figures.cadence_per_min), pick((r) => r.figures.rms_error_mm)] as uPlot.AlignedData,
      leftOut: all.filter((row) => leftOut.has(row.session.id)),
    };
  }, [history.data, progress.data, leftOut]);

  if (subject.error) return <main class="page"><ErrorNotice error={subject.error} action="load the subject" /></main>;
  const s = subject.data;
  if (!s) return <main class="page"><p aria-busy="true">Loading…</p></main>;
  // Admins and the care team: identity, notes, planning. Everyone else: the pseudonym only.
  const treats = canRunSessions(user) && s.access === "full";

  const showIdentity = () =>
    void identity.run(async () => {
      setShownIdentity(await api.get("/api/v1/subjects/{subject_id}/identity", { path: { subject_id: s.id } }));
    });

  return (
    <main class="page">
      <div class="page-title">
        <h1>Subject {s.code}</h1>
        <div class="actions">
          {treats ? (
            <>
              <button type="button" class="primary" onClick={() => navigate(`/sessions/new?subject=${s.id}`)}>
                Plan a session
              </button>
              <a class="button" href={`/subjects/${s.id}/edit`}>Edit</a>
            </>
          ) : null}
          <a class="button" href={`/subjects/${s.id}/progress`}>Progress by week (printable)</a>
          <a class="button" href={`/subjects/${s.id}/participation`}>Participation model</a>
          <a class="button" href={apiUrl("/api/v1/subjects/{subject_id}/export.zip", { path: { subject_id: s.id } })} download>
            Download all sessions (zip)
          </a>
        </div>
      </div>
      {canRunSessions(user) && !treats ? (
        <p class="notice" data-testid="not-on-care-team">
          You are not on this subject's care team, so you see its pseudonymous record only: no identifying
          details or notes, and you cannot plan or run its sessions. An admin or a member of its care team can add you.
        </p>
      ) : null}
      <section class="card">
        <dl class="facts">
          <div><dt>Sex</dt><dd>{s.sex ?? "—"}</dd></div>
          <div><dt>Birth year</dt><dd>{s.birth_year ?? "—"}</dd></div>
          <div><dt>Affected side</dt><dd>{s.affected_side}</dd></div>
          <div><dt>Diagnosis</dt><dd>{s.diagnosis ?? "—"}</dd></div>
          <div><dt>Height</dt><dd>{num(s.height_mm, 0, "mm")}</dd></div>
          <div><dt>Weight</dt><dd>{num(s.weight_kg, 1, "kg")}</dd></div>
          <div><dt>Thigh length</dt><dd>{num(s.thigh_length_mm, 0, "mm")}</dd></div>
          <div><dt>Calf length</dt><dd>{num(s.calf_length_mm, 0, "mm")}</dd></div>
          <div><dt>Range of motion</dt><dd data-testid="subject-rom">hip {num(-(s.rom_hip_extension_deg ?? 30), 0)}…{num(s.rom_hip_flexion_deg ?? 120, 0)}°,
            knee {num(s.rom_knee_extension_deg ?? 0, 0)}…{num(s.rom_knee_flexion_deg ?? 135, 0)}°{[s.rom_hip_flexion_deg, s.rom_hip_extension_deg,
              s.rom_knee_flexion_deg, s.rom_knee_extension_deg].every((v) => v == null) ? " (the norm)" : ""}</dd></div>
        </dl>
        {s.notes ? <p class="notes"><strong>Notes:</strong> {s.notes}</p> : null}
        {treats ? (
          shownIdentity ? (
            <p class="identity">
              <strong>Identity:</strong> {shownIdentity.full_name}
              {shownIdentity.date_of_birth ? `, born ${shownIdentity.date_of_birth}` : ""}
              {shownIdentity.contact ? `, ${shownIdentity.contact}` : ""}{" "}
              <button type="button" class="link" onClick={() => setShownIdentity(null)}>Hide</button>
            </p>
          ) : (
            <button type="button" onClick={showIdentity} disabled={identity.busy}>
              Show identifying details (recorded in the audit log)
            </button>
          )
        ) : null}
        <ErrorNotice error={identity.error} action="show the identifying details" />
      </section>
      {canRunSessions(user) ? <CareTeamCard subjectId={s.id} onChange={subject.reload} /> : null}

      <h2>History</h2>
      <ErrorNotice error={history.error} action="load the sessions" />
      <ErrorNotice error={progress.error} action="tell which sessions trained (the trends need it)" />
      {history.data && history.data.length === 0 ? <p class="empty">No sessions yet.</p> : null}
      {trend.count > 0 ? (
        <div class="chart-grid" data-testid="history-trends">
          <Chart title="MCF features: MAV and RMS" xLabel="session date" yLabel="N" xTime data={trend.features}
            series={[{ label: "MAV (N)", stroke: "#2563eb", points: true }, { label: "RMS (N)", stroke: "#dc2626", points: true }]} height={200} />
          <Chart title="MCF features: VAR and ZC" xLabel="session date" yLabel="VAR (N²)" y2Label="ZC" xTime data={trend.variance}
            series={[{ label: "VAR (N²)", stroke: "#7c3aed", points: true }, { label: "ZC", stroke: "#059669", points: true, scale: "y2" }]} height={200} />
          <Chart title="Questionnaire score" xLabel="session date" yLabel="score (1–5)" xTime data={trend.score} yRange={[0.5, 5.5]}
            series={[{ label: "score", stroke: "#ea580c", points: true }]} height={200} />
          {trend.rated ? (
            <Chart title="Exertion (Borg CR10) and pain (0–10)" xLabel="session date" yLabel="rating (0–10)" xTime data={trend.ratings} yRange={[-0.5, 10.5]}
              series={[{ label: "exertion (CR10)", stroke: "#b45309", points: true }, { label: "pain (0–10)", stroke: "#be123c", points: true, dash: [6, 4] }]}
              height={200} testId="chart-ratings" />
          ) : null}
          <Chart title="Cadence and tracking error" xLabel="session date" yLabel="cycles/min" y2Label="RMS error (mm)" xTime data={trend.cadence}
            series={[{ label: "cadence (cycles/min)", stroke: "#0891b2", points: true }, { label: "RMS error (mm)", stroke: "#be123c", points: true, scale: "y2" }]} height={200} />
        </div>
      ) : null}
      {trend.leftOut.length > 0 ? (
        <div class="notice" data-testid="trends-left-out">
          <p>Left out of the trends: sessions that did not train (at least {num(progress.data?.rule.min_active_s ?? null, 0)} s of
            active phase and {progress.data?.rule.min_cycles ?? "—"} completed cycle).</p>
          <ul>
            {trend.leftOut.map((row) => (
              <li key={row.session.id} data-testid={`left-out-${row.session.id}`}>
                {dateTime(row.session.started_at ?? row.session.created_at)}: <span class="badge not-trained">not trained</span>{" "}
                {leftOut.get(row.session.id)} — <a href={`/sessions/${row.session.id}/report`}>report</a>
              </li>
            ))}
          </ul>
        </div>
      ) : null}
      {history.data && history.data.length > 0 ? (
        <div class="table-scroll">
          <table class="list" data-testid="history-table">
            <caption class="sr-only">Sessions of {s.code}</caption>
            <thead>
              <tr>
                <th scope="col">Date</th><th scope="col">Mode</th><th scope="col">Status</th>
                <th scope="col">Duration</th><th scope="col">Cycles</th><th scope="col">Cadence (/min)</th>
                <th scope="col">RMS error (mm)</th><th scope="col">MAV (N)</th><th scope="col">RMS (N)</th>
                <th scope="col">VAR (N²)</th><th scope="col">ZC</th><th scope="col">Score</th><th scope="col">Exertion (CR10)</th>
                <th scope="col">Pain (0–10)</th><th scope="col">Open</th>
              </tr>
            </thead>
            <tbody>
              {history.data.map(({ session, figures, questionnaire }) => (
                <tr key={session.id}>
                  <td>{dateTime(session.started_at ?? session.created_at)}</td>
                  <td>{MODE_LABEL[session.mode]}</td>
                  <td><span class={`status status-${session.status}`}>{session.status}</span>{session.synthetic ? " (simulated)" : ""}
                    {leftOut.has(session.id) ? <> <span class="badge not-trained" title={leftOut.get(session.id)}>not trained</span></> : null}</td>
                  <td>{num(figures.duration_s, 0, "s")}</td>
                  <td>{figures.cycles ?? "—"}</td>
                  <td>{num(figures.cadence_per_min, 1)}</td>
                  <td>{num(figures.rms_error_mm, 2)}</td>
                  <td>{num(figures.mav_n, 1)}</td>
                  <td>{num(figures.rms_n, 1)}</td>
                  <td>{num(figures.var_n2, 0)}</td>
                  <td>{figures.zc ?? "—"}</td>
                  <td>{questionnaire ? `${questionnaire.score} (${questionnaire.feeling})` : "—"}</td>
                  <td>{questionnaire?.borg_cr10 ?? "—"}</td>
                  <td>{questionnaire?.pain_nrs ?? "—"}</td>
                  <td class="actions">
                    {isLive(session.status) ? <a href={`/sessions/${session.id}/live`}>Live</a> : null}
                    {!isLive(session.status) ? <a href={`/sessions/${session.id}/report`}>Report</a> : null}
                    {!isLive(session.status) && !session.has_questionnaire && treats ? (
                      <a href={`/sessions/${session.id}/questionnaire`}>Questionnaire</a>
                    ) : null}
                  </td>
                </tr>
              ))}
            </tbody>
          </table>
        </div>
      ) : history.loading ? (
        <p aria-busy="true">Loading the history…</p>
      ) : null}
    </main>
  );
}
