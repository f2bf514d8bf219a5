/** The subjects: search by code or diagnosis, open one, create one. */
import { useEffect, useState } from "preact/hooks";
import { api } from "../api/client";
import { ErrorNotice } from "../components/ErrorNotice";
import { Pager } from "../components/Pager";
import { canRunSessions, useAuth } from "../lib/auth";
import { dateOnly } from "../lib/format";
import { navigate, useLocation } from "../lib/router";
import { useApi } from "../lib/useApi";

const PAGE = 25;

export function SubjectsPage() {
  const { user } = useAuth();
  const { query } = useLocation();
  const [search, setSearch] = useState(query.get("search") ?? "");
  const [debounced, setDebounced] = useState(search);
  const [offset, setOffset] = useState(0);

  useEffect(() => {
    const timer = window.setTimeout(() => {
      setDebounced(search.trim());
      setOffset(0);
    }, 250);
    return () => window.clearTimeout(timer);
  }, [search]);

  const subjects = useApi(
    (signal) =>
      api.get("/api/v1/subjects", { query: { search: debounced || null, limit: PAGE, offset }, signal }),
    [debounced, offset],
  );

  return (
    <main class="page">
      <div class="page-title">
        <h1>Subjects</h1>
        {canRunSessions(user) ? (
          <a class="button primary" href="/subjects/new">
            + New subject
          </a>
        ) : null}
      </div>
      <div class="field search">
        <label for="subject-search">Search by code or diagnosis</label>
        <input
          id="subject-search"
          type="search"
          value={search}
          placeholder="e.g. S012 or stroke"
          onInput={(e) => setSearch((e.currentTarget as HTMLInputElement).value)}
        />
      </div>
      <ErrorNotice error={subjects.error} action="load the subjects" />
      {subjects.data ? (
        subjects.data.items.length === 0 ? (
          <p class="empty">{debounced ? `No subject matches “${debounced}”.` : "No subjects yet: create the first one."}</p>
        ) : (
          <table class="list" data-testid="subjects-table">
            <caption class="sr-only">Subjects</caption>
            <thead>
              <tr>
                <th scope="col">Code</th>
                <th scope="col">Sex</th>
                <th scope="col">Born</th>
                <th scope="col">Affected side</th>
                <th scope="col">Diagnosis</th>
                <th scope="col">Created</th>
                <th scope="col"><span class="sr-only">Actions</span></th>
              </tr>
            </thead>
            <tbody>
              {subjects.data.items.map((s) => (
                <tr key={s.id}>
                  <th scope="row">
                    <a href={`/subjects/${s.id}`}>{s.code}</a>
                  </th>
                  <td>{s.sex ?? "—"}</td>
                  <td>{s.birth_year ?? "—"}</td>
                  <td>{s.affected_side}</td>
                  <td>{s.diagnosis ?? "—"}</td>
                  <td>{dateOnly(s.created_at)}</td>
                  <td class="actions">
                    {canRunSessions(user) && s.access === "full" ? (
                      <button type="button" onClick={() => navigate(`/sessions/new?subject=${s.id}`)}>
                        Plan session
                      </button>
                    ) : canRunSessions(user) ? (
                      <span class="muted" title="Only the subject's care team and admins plan its sessions">not on its care team</span>
                    ) : null}
                  </td>
                </tr>
              ))}
            </tbody>
          </table>
        )
      ) : subjects.loading ? (
        <p aria-busy="true">Loading…</p>
      ) : null}
      {subjects.data ? (
        <Pager offset={offset} limit={PAGE} count={subjects.data.count} onOffset={setOffset} />
      ) : null}
    </main>
  );
}
