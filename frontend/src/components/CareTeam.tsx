/**
 * A subject's care team: who treats it (they and admins see its identity and notes and plan
 * its sessions). Admins and members add and remove therapists; others see the list only.
 */
import { useState } from "preact/hooks";
import { api } from "../api/client";
import { dateTime } from "../lib/format";
import { useAction, useApi } from "../lib/useApi";
import { ErrorNotice } from "./ErrorNotice";

export function CareTeamCard({ subjectId, onChange }: { subjectId: number; onChange: () => void }) {
  const team = useApi(
    (signal) => api.get("/api/v1/subjects/{subject_id}/care-team", { path: { subject_id: subjectId }, signal }),
    [subjectId],
  );
  const action = useAction();
  const [chosen, setChosen] = useState("");
  const change = (method: "put" | "delete", userId: number) =>
    void action
      .run(() =>
        method === "put"
          ? api.put("/api/v1/subjects/{subject_id}/care-team/{user_id}", { path: { subject_id: subjectId, user_id: userId } })
          : api.delete("/api/v1/subjects/{subject_id}/care-team/{user_id}", { path: { subject_id: subjectId, user_id: userId } }),
      )
      .then((result) => {
        if (result === undefined) return;
        setChosen("");
        team.reload();
        onChange();
      });

  return (
    <section class="card" data-testid="care-team">
      <h2>Care team</h2>
      <ErrorNotice error={team.error} action="load the care team" />
      {team.data ? (
        <>
          {team.data.members.length === 0 ? (
            <p class="empty">No therapist is on this subject's care team: only admins see its identifying details.</p>
          ) : (
            <ul class="care-team">
              {team.data.members.map((member) => (
                <li key={member.user_id}>
                  <strong>{member.display_name || member.username}</strong> ({member.username}), since{" "}
                  {dateTime(member.added_at)}
                  {member.added_by ? `, added by ${member.added_by}` : ""}{" "}
                  {team.data?.can_manage ? (
                    <button type="button" class="link" disabled={action.busy} onClick={() => change("delete", member.user_id)}>
                      Remove
                    </button>
                  ) : null}
                </li>
              ))}
            </ul>
          )}
          {team.data.can_manage && team.data.candidates.length > 0 ? (
            <div class="row">
              <div class="field">
                <label for="care-team-add">Add a therapist</label>
                <select id="care-team-add" value={chosen} onChange={(e) => setChosen((e.currentTarget as HTMLSelectElement).value)}>
                  <option value="">choose…</option>
                  {team.data.candidates.map((c) => (
                    <option value={String(c.user_id)}>{c.display_name ? `${c.display_name} (${c.username})` : c.username}</option>
                  ))}
                </select>
              </div>
              <button type="button" disabled={!chosen || action.busy} onClick={() => change("put", Number(chosen))}>
                Add to the care team
              </button>
            </div>
          ) : null}
        </>
      ) : team.loading ? (
        <p aria-busy="true">Loading…</p>
      ) : null}
      <ErrorNotice error={action.error} action="change the care team" />
    </section>
  );
}
