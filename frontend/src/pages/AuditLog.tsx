/**
 * The audit log, for admins: filter by user, subject, action, outcome and time range; page
 * through it; download the same selection as CSV; check the hash chain. Reading it is audited.
 */
import { useState } from "preact/hooks";
import { api, apiUrl } from "../api/client";
import { ErrorNotice } from "../components/ErrorNotice";
import { Pager } from "../components/Pager";
import { dateTime } from "../lib/format";
import { useAction, useApi } from "../lib/useApi";

const PAGE = 50;
const OUTCOMES = ["", "ok", "denied", "error"] as const;

interface Filters {
  actor: string;
  subject_code: string;
  action: string;
  outcome: (typeof OUTCOMES)[number];
  from: string;
  to: string;
}

const EMPTY: Filters = { actor: "", subject_code: "", action: "", outcome: "", from: "", to: "" };

function query(filters: Filters) {
  return {
    actor: filters.actor.trim() || null,
    subject_code: filters.subject_code.trim() || null,
    action: filters.action.trim() || null,
    outcome: filters.outcome || null,
    from: filters.from || null,
    to: filters.to || null,
  };
}

export function AuditLogPage() {
  const [draft, setDraft] = useState<Filters>(EMPTY);
  const [filters, setFilters] = useState<Filters>(EMPTY);
  const [offset, setOffset] = useState(0);
  const events = useApi(
    (signal) => api.get("/api/v1/audit", { query: { ...query(filters), limit: PAGE, offset }, signal }),
    [filters, offset],
  );
  const verify = useAction();
  const [verdict, setVerdict] = useState<string | null>(null);
  const set = (name: keyof Filters) => (e: Event) => setDraft({ ...draft, [name]: (e.currentTarget as HTMLInputElement).value });
  const field = (name: "actor" | "subject_code" | "action", label: string, hint: string) => (
    <div class="field">
      <label for={`audit-${name}`}>{label}</label>
      <input id={`audit-${name}`} type="text" value={draft[name]} placeholder={hint} onInput={set(name)} />
    </div>
  );
  const day = (name: "from" | "to", label: string) => (
    <div class="field">
      <label for={`audit-${name}`}>{label}</label>
      <input id={`audit-${name}`} type="date" value={draft[name]} onInput={set(name)} />
    </div>
  );

  return (
    <main class="page">
      <div class="page-title">
        <h1>Audit log</h1>
        <div class="actions">
          <a class="button" href={apiUrl("/api/v1/audit/export.csv", { query: query(filters) })} download>
            Download as CSV
          </a>
          <button type="button" disabled={verify.busy}
            onClick={() => void verify.run(async () => setVerdict((await api.get("/api/v1/audit/verify")).message))}>
            Verify the hash chain
          </button>
        </div>
      </div>
      {verdict ? <p class="notice" data-testid="audit-verdict">{verdict}</p> : null}
      <ErrorNotice error={verify.error} action="verify the audit log" />
      <form class="row" onSubmit={(e) => { e.preventDefault(); setFilters(draft); setOffset(0); }}>
        {field("actor", "User", "username")}
        {field("subject_code", "Subject", "code, e.g. S-014")}
        {field("action", "Action", "e.g. subject.identity.read or subject.")}
        <div class="field">
          <label for="audit-outcome">Outcome</label>
          <select id="audit-outcome" value={draft.outcome}
            onChange={(e) => setDraft({ ...draft, outcome: (e.currentTarget as HTMLSelectElement).value as Filters["outcome"] })}>
            {OUTCOMES.map((o) => <option value={o}>{o || "any"}</option>)}
          </select>
        </div>
        {day("from", "From")}
        {day("to", "To (inclusive)")}
        <button type="submit" class="primary">Apply</button>
        <button type="button" onClick={() => { setDraft(EMPTY); setFilters(EMPTY); setOffset(0); }}>Clear</button>
      </form>
      <ErrorNotice error={events.error} action="load the audit log" />
      {events.data && events.data.items.length === 0 ? <p class="empty">No audit events match.</p> : null}
      {events.data && events.data.items.length > 0 ? (
        <div class="table-scroll">
          <table class="list" data-testid="audit-table">
            <caption class="sr-only">Audit events</caption>
            <thead>
              <tr><th scope="col">#</th><th scope="col">When</th><th scope="col">User</th><th scope="col">Action</th>
                <th scope="col">Object</th><th scope="col">Subject</th><th scope="col">Outcome</th><th scope="col">Detail</th></tr>
            </thead>
            <tbody>
              {events.data.items.map((e) => (
                <tr key={e.id}>
                  <td>{e.id}</td>
                  <td>{dateTime(e.at)}</td>
                  <td>{e.actor}</td>
                  <td><code>{e.action}</code></td>
                  <td>{e.object_type}{e.object_id ? ` ${e.object_id}` : ""}</td>
                  <td>{e.subject_id !== null ? <a href={`/subjects/${e.subject_id}`}>{e.subject_code ?? e.subject_id}</a> : "—"}</td>
                  <td><span class={`outcome outcome-${e.outcome}`}>{e.outcome}</span></td>
                  <td><code class="detail">{e.detail ? JSON.stringify(e.detail) : ""}</code></td>
                </tr>
              ))}
            </tbody>
          </table>
        </div>
      ) : events.loading ? <p aria-busy="true">Loading…</p> : null}
      {events.data ? <Pager offset={offset} limit={PAGE} count={events.data.count} onOffset={setOffset} /> : null}
    </main>
  );
}
