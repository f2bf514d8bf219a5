/**
 * Administration: staff accounts and their roles (create, change role, deactivate, reset the
 * password, unlock after failed sign-ins) and the robots with their tokens (register, rotate, remove). A generated password
 * or token is shown once, as the API returns it once.
 */
import { useState } from "preact/hooks";
import { api } from "../api/client";
import type { Role } from "../api/types";
import { ErrorNotice } from "../components/ErrorNotice";
import { Secret } from "../components/Secret";
import { useAuth } from "../lib/auth";
import { field, textProblem } from "../lib/fields";
import { dateTime } from "../lib/format";
import { LatchNotice, RobotBadge } from "../components/RobotState";
import { useLiveState } from "../lib/robots";
import { useAction, useApi } from "../lib/useApi";

const ROLES = (field("UserCreate", "role").enum ?? ["admin", "therapist", "researcher"]) as Role[];

function Users() {
  const { user: me } = useAuth();
  const users = useApi((signal) => api.get("/api/v1/users", { query: { limit: 200 }, signal }), []);
  const action = useAction();
  const [username, setUsername] = useState("");
  const [displayName, setDisplayName] = useState("");
  const [role, setRole] = useState<Role>("therapist");
  const [secret, setSecret] = useState<{ label: string; value: string } | null>(null);
  const usernameProblem = username ? textProblem(field("UserCreate", "username"), username, true) : null;

  const create = (event: Event) => {
    event.preventDefault();
    void action.run(async () => {
      const created = await api.post("/api/v1/users", { body: { username, display_name: displayName, role } });
      if (created.password) setSecret({ label: `Password of ${created.username}`, value: created.password });
      setUsername("");
      setDisplayName("");
      users.reload();
    });
  };
  const update = (id: number, body: { role?: Role; active?: boolean }) =>
    void action.run(async () => {
      await api.patch("/api/v1/users/{user_id}", { path: { user_id: id }, body });
      users.reload();
    });
  const unlock = (id: number) =>
    void action.run(async () => {
      await api.post("/api/v1/users/{user_id}/unlock", { path: { user_id: id } });
      users.reload();
    });
  const reset = (id: number, name: string) =>
    void action.run(async () => {
      if (!window.confirm(`Reset the password of ${name}? Their browser sessions end.`)) return;
      const done = await api.post("/api/v1/users/{user_id}/password", { path: { user_id: id }, body: {} });
      if (done.password) setSecret({ label: `New password of ${name}`, value: done.password });
    });

  return (
    <section class="card" aria-labelledby="users-title">
      <h2 id="users-title">Users and roles</h2>
      {secret ? <Secret label={secret.label} value={secret.value} onDone={() => setSecret(null)} /> : null}
      <ErrorNotice error={users.error} action="load the users" />
      <ErrorNotice error={action.error} action="change the users" />
      {users.data ? (
        <table class="list" data-testid="users-table">
          <thead><tr><th scope="col">Username</th><th scope="col">Name</th><th scope="col">Role</th><th scope="col">Active</th><th scope="col">Created</th><th scope="col"><span class="sr-only">Actions</span></th></tr></thead>
          <tbody>
            {users.data.items.map((u) => (
              <tr key={u.id}>
                <th scope="row">{u.username}</th>
                <td>{u.display_name || "—"}</td>
                <td>
                  <label class="sr-only" for={`role-${u.id}`}>Role of {u.username}</label>
                  <select id={`role-${u.id}`} value={u.role} disabled={action.busy || u.id === me?.id}
                    onChange={(e) => update(u.id, { role: (e.currentTarget as HTMLSelectElement).value as Role })}>
                    {ROLES.map((r) => <option value={r}>{r}</option>)}
                  </select>
                </td>
                <td>
                  {u.active ? "yes" : "no"}
                  {u.failed_logins > 0 ? <span class="muted" data-testid={`failed-${u.username}`}>{` · ${u.failed_logins} failed sign-in${u.failed_logins === 1 ? "" : "s"}`}</span> : null}
                  {u.locked_until ? <span class="muted">{` · delayed until ${dateTime(u.locked_until)}`}</span> : null}
                </td>
                <td>{dateTime(u.created_at)}</td>
                <td class="actions">
                  {u.id !== me?.id ? (
                    <>
                      <button type="button" onClick={() => update(u.id, { active: !u.active })} disabled={action.busy}>
                        {u.active ? "Deactivate" : "Reactivate"}
                      </button>
                      <button type="button" onClick={() => reset(u.id, u.username)} disabled={action.busy}>Reset password</button>
                      {u.failed_logins > 0 || u.locked_until ? (
                        <button type="button" onClick={() => unlock(u.id)} disabled={action.busy} aria-label={`Unlock ${u.username}`}>Unlock</button>
                      ) : null}
                    </>
                  ) : <span class="muted">you</span>}
                </td>
              </tr>
            ))}
          </tbody>
        </table>
      ) : null}
      <form class="inline-form" onSubmit={create} aria-label="New user">
        <h3>New user</h3>
        <div class="row wrap">
          <div class={`field${usernameProblem ? " invalid" : ""}`}>
            <label for="new-username">Username</label>
            <input id="new-username" value={username} autocomplete="off" onInput={(e) => setUsername((e.currentTarget as HTMLInputElement).value)} />
            {usernameProblem ? <div class="help"><span class="field-error">Username: {usernameProblem}</span></div> : null}
          </div>
          <div class="field">
            <label for="new-display">Display name</label>
            <input id="new-display" value={displayName} onInput={(e) => setDisplayName((e.currentTarget as HTMLInputElement).value)} />
          </div>
          <div class="field">
            <label for="new-role">Role</label>
            <select id="new-role" value={role} onChange={(e) => setRole((e.currentTarget as HTMLSelectElement).value as Role)}>
              {ROLES.map((r) => <option value={r}>{r}</option>)}
            </select>
          </div>
        </div>
        <button type="submit" class="primary" disabled={!username || Boolean(usernameProblem) || action.busy}>
          Create (a password is generated)
        </button>
      </form>
    </section>
  );
}

function Robots() {
  const robots = useApi((signal) => api.get("/api/v1/robots", { query: { limit: 200 }, signal }), []);
  const live = useLiveState();
  const action = useAction();
  const [name, setName] = useState("");
  const [secret, setSecret] = useState<{ label: string; value: string } | null>(null);
  const nameProblem = name ? textProblem(field("RobotCreate", "name"), name, true) : null;

  const register = (event: Event) => {
    event.preventDefault();
    void action.run(async () => {
      const created = await api.post("/api/v1/robots", { body: { name } });
      setSecret({ label: `Robot token of ${created.name} (give it to its controller: helrr controller --robot-token …)`, value: created.token });
      setName("");
      robots.reload();
    });
  };
  const rotate = (id: number, robotName: string) =>
    void action.run(async () => {
      if (!window.confirm(`Replace the token of ${robotName}? The old one stops working at once.`)) return;
      const created = await api.post("/api/v1/robots/{robot_id}/token", { path: { robot_id: id } });
      setSecret({ label: `New robot token of ${created.name}`, value: created.token });
      robots.reload();
    });
  const remove = (id: number, robotName: string) =>
    void action.run(async () => {
      if (!window.confirm(`Remove robot ${robotName}? Its sessions stay, without the robot.`)) return;
      await api.delete("/api/v1/robots/{robot_id}", { path: { robot_id: id } });
      robots.reload();
    });

  return (
    <section class="card" aria-labelledby="robots-title">
      <h2 id="robots-title">Robots and their tokens</h2>
      {secret ? <Secret label={secret.label} value={secret.value} onDone={() => setSecret(null)} /> : null}
      <ErrorNotice error={robots.error} action="load the robots" />
      <ErrorNotice error={action.error} action="change the robots" />
      {robots.data ? (
        <table class="list" data-testid="robots-table">
          <thead><tr><th scope="col">Name</th><th scope="col">Link</th><th scope="col">Token</th><th scope="col">Software</th><th scope="col">Last seen</th><th scope="col"><span class="sr-only">Actions</span></th></tr></thead>
          <tbody>
            {robots.data.items.map((r) => {
              const link = live.robots.get(r.id);
              return (
                <tr key={r.id}>
                  <th scope="row">{r.name}</th>
                  <td><RobotBadge robot={link} /> <LatchNotice robot={link} compact /></td>
                  <td><code>{r.token_prefix}…</code></td>
                  <td>{r.software_version ?? "—"}</td>
                  <td>{dateTime(r.last_seen_at)}</td>
                  <td class="actions">
                    <button type="button" onClick={() => rotate(r.id, r.name)} disabled={action.busy}>Rotate token</button>
                    <button type="button" onClick={() => remove(r.id, r.name)} disabled={action.busy}>Remove</button>
                  </td>
                </tr>
              );
            })}
          </tbody>
        </table>
      ) : null}
      <form class="inline-form" onSubmit={register} aria-label="Register a robot">
        <h3>Register a robot</h3>
        <div class={`field${nameProblem ? " invalid" : ""}`}>
          <label for="new-robot">Name</label>
          <input id="new-robot" value={name} autocomplete="off" onInput={(e) => setName((e.currentTarget as HTMLInputElement).value)} />
          {nameProblem ? <div class="help"><span class="field-error">Name: {nameProblem}</span></div> : null}
        </div>
        <button type="submit" class="primary" disabled={!name || Boolean(nameProblem) || action.busy}>Register</button>
      </form>
    </section>
  );
}

export function AdminPage() {
  const { user } = useAuth();
  if (user?.role !== "admin") {
    return <main class="page"><h1>Admin</h1><p>This page is for administrators.</p></main>;
  }
  return (
    <main class="page">
      <h1>Admin</h1>
      <Users />
      <Robots />
    </main>
  );
}
