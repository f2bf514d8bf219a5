/**
 * Every session, newest first, filtered by status and mode; live ones link to the live view.
 * Statuses follow the live state's pushes (lib/robots.ts) and the list is read again after a
 * reconnect, so a session that starts, pauses or ends elsewhere shows it here without a reload.
 */
import { useEffect, useState } from "preact/hooks";
import { api } from "../api/client";
import { ErrorNotice } from "../components/ErrorNotice";
import { Pager } from "../components/Pager";
import { MODE_LABEL, dateTime } from "../lib/format";
import { laterStatus, useLiveState } from "../lib/robots";
import { isLive } from "../lib/sessions";
import { useApi } from "../lib/useApi";

const PAGE = 25;
const STATUSES = ["", "planned", "running", "paused", "completed", "aborted", "fault"] as const;

export function SessionsPage() {
  const [status, setStatus] = useState<(typeof STATUSES)[number]>("");
  const [mode, setMode] = useState<"" | "motomed" | "cpm">("");
  const [offset, setOffset] = useState(0);
  const sessions = useApi(
    (signal) => api.get("/api/v1/sessions", { query: { status: status || null, mode: mode || null, limit: PAGE, offset }, signal }),
    [status, mode, offset],
  );
  const live = useLiveState();
  // A reconnect may have missed pushes, and a filtered list changes its rows: read it again.
  useEffect(() => {
    if (live.generation > 1) sessions.reload();
  }, [live.generation]);
  const pushedCount = live.sessions.size;
  useEffect(() => {
    if (status && pushedCount > 0) sessions.reload();
  }, [pushedCount, status]);
  return (
    <main class="page">
      <div class="page-title">
        <h1>Sessions</h1>
        <a class="button primary" href="/sessions/new">+ Plan a session</a>
      </div>
      <div class="row">
        <div class="field">
          <label for="sessions-status">Status</label>
          <select id="sessions-status" value={status} onChange={(e) => { setStatus((e.currentTarget as HTMLSelectElement).value as typeof status); setOffset(0); }}>
            {STATUSES.map((s) => <option value={s}>{s || "any"}</option>)}
          </select>
        </div>
        <div class="field">
          <label for="sessions-mode">Mode</label>
          <select id="sessions-mode" value={mode} onChange={(e) => { setMode((e.currentTarget as HTMLSelectElement).value as typeof mode); setOffset(0); }}>
            <option value="">any</option><option value="motomed">MOTomed</option><option value="cpm">CPM</option>
          </select>
        </div>
      </div>
      <ErrorNotice error={sessions.error} action="load the sessions" />
      {sessions.data && sessions.data.items.length === 0 ? <p class="empty">No sessions match.</p> : null}
      {sessions.data && sessions.data.items.length > 0 ? (
        <table class="list" data-testid="sessions-table">
          <caption class="sr-only">Sessions</caption>
          <thead><tr><th scope="col">#</th><th scope="col">When</th><th scope="col">Subject</th><th scope="col">Mode</th>
            <th scope="col">Robot</th><th scope="col">Status</th><th scope="col">Open</th></tr></thead>
          <tbody>
            {sessions.data.items.map((row) => {
              const pushed = live.sessions.get(row.id);
              const s = pushed ? { ...row, status: laterStatus(row.status, pushed.status) as typeof row.status } : row;
              return (
              <tr key={s.id} data-testid={`session-row-${s.id}`}>
                <td>{s.id}</td>
                <td>{dateTime(s.started_at ?? s.created_at)}</td>
                <td><a href={`/subjects/${s.subject_id}`}>{s.subject_code}</a></td>
                <td>{MODE_LABEL[s.mode]}</td>
                <td>{s.robot_name ?? "—"}</td>
                <td><span class={`status status-${s.status}`} data-testid="session-row-status">{s.status}</span>{s.synthetic ? " (simulated)" : ""}</td>
                <td class="actions">
                  {isLive(s.status) ? <a href={`/sessions/${s.id}/live`}>Live view</a> : <a href={`/sessions/${s.id}/report`}>Report</a>}
                </td>
              </tr>
              );
            })}
          </tbody>
        </table>
      ) : null}
      {sessions.data ? <Pager offset={offset} limit={PAGE} count={sessions.data.count} onOffset={setOffset} /> : null}
    </main>
  );
}
