/**
 * The signed-in user's own account: change the password, see, make and revoke personal API
 * tokens (a new token is shown once, as the API returns it once), and, for admins, the
 * optional one-time-code second factor (enrol with a QR code, confirm with a code, remove).
 */
import { useState } from "preact/hooks";
import { api } from "../api/client";
import { ErrorNotice } from "../components/ErrorNotice";
import { Secret } from "../components/Secret";
import { checkSession, useAuth } from "../lib/auth";
import { field, textProblem } from "../lib/fields";
import { dateTime } from "../lib/format";
import { useAction, useApi } from "../lib/useApi";

const PASSWORD_FIELD = field("PasswordChange", "new_password");
const MIN_PASSWORD = PASSWORD_FIELD.minLength ?? 12;
const CODE_PATTERN = "[0-9]{6}";

function value(event: Event): string {
  return (event.currentTarget as HTMLInputElement).value;
}

function PasswordForm() {
  const action = useAction();
  const [current, setCurrent] = useState("");
  const [next, setNext] = useState("");
  const [repeat, setRepeat] = useState("");
  const [done, setDone] = useState(false);
  const tooShort = next !== "" && next.length < MIN_PASSWORD;
  const mismatch = repeat !== "" && repeat !== next;

  const submit = (event: Event) => {
    event.preventDefault();
    setDone(false);
    void action.run(async () => {
      await api.put("/api/v1/auth/me/password", { body: { current_password: current, new_password: next } });
      setCurrent("");
      setNext("");
      setRepeat("");
      setDone(true);
    });
  };

  return (
    <section class="card" aria-labelledby="password-title">
      <h2 id="password-title">Password</h2>
      <form class="inline-form" onSubmit={submit} aria-label="Change password">
        <div class="row wrap">
          <div class="field">
            <label for="pw-current">Current password</label>
            <input id="pw-current" type="password" autocomplete="current-password" required value={current}
              onInput={(e) => setCurrent(value(e))} />
          </div>
          <div class={`field${tooShort ? " invalid" : ""}`}>
            <label for="pw-new">New password</label>
            <input id="pw-new" type="password" autocomplete="new-password" required value={next}
              onInput={(e) => setNext(value(e))} aria-describedby="pw-new-help" />
            <div class="help" id="pw-new-help">
              {tooShort
                ? <span class="field-error">New password: at least {MIN_PASSWORD} characters</span>
                : `At least ${MIN_PASSWORD} characters, not a common password; a few unrelated words make a good one.`}
            </div>
          </div>
          <div class={`field${mismatch ? " invalid" : ""}`}>
            <label for="pw-repeat">Repeat the new password</label>
            <input id="pw-repeat" type="password" autocomplete="new-password" required value={repeat}
              onInput={(e) => setRepeat(value(e))} />
            {mismatch ? <div class="help"><span class="field-error">The two new passwords differ</span></div> : null}
          </div>
        </div>
        <ErrorNotice error={action.error} action="change the password" />
        {done ? <p class="notice" role="status">Password changed. Your other browser sessions were signed out.</p> : null}
        <button type="submit" class="primary" disabled={action.busy || !current || !next || tooShort || next !== repeat}>
          Change password
        </button>
      </form>
    </section>
  );
}

function Tokens() {
  const tokens = useApi((signal) => api.get("/api/v1/auth/tokens", { signal }), []);
  const action = useAction();
  const [name, setName] = useState("");
  const [days, setDays] = useState("90");
  const [secret, setSecret] = useState<{ label: string; value: string } | null>(null);
  const nameProblem = name ? textProblem(field("TokenCreate", "name"), name, true) : null;

  const create = (event: Event) => {
    event.preventDefault();
    void action.run(async () => {
      const created = await api.post("/api/v1/auth/tokens", {
        body: { name, expires_in_days: days === "never" ? null : Number(days) },
      });
      setSecret({ label: `API token "${created.name}" (send it as 'Authorization: Bearer …')`, value: created.token });
      setName("");
      tokens.reload();
    });
  };
  const revoke = (id: number, tokenName: string) =>
    void action.run(async () => {
      if (!window.confirm(`Revoke the token "${tokenName}"? Scripts using it stop working at once.`)) return;
      await api.delete("/api/v1/auth/tokens/{token_id}", { path: { token_id: id } });
      tokens.reload();
    });

  const state = (t: { revoked_at: string | null; expires_at: string | null }) => {
    if (t.revoked_at) return `revoked ${dateTime(t.revoked_at)}`;
    if (t.expires_at && new Date(t.expires_at) <= new Date()) return "expired";
    return t.expires_at ? `valid until ${dateTime(t.expires_at)}` : "valid, never expires";
  };

  return (
    <section class="card" aria-labelledby="tokens-title">
      <h2 id="tokens-title">Personal API tokens</h2>
      <p class="muted">For scripts that read and export records as you (see the API documentation at <a href="/docs">/docs</a>).</p>
      {secret ? <Secret label={secret.label} value={secret.value} onDone={() => setSecret(null)} /> : null}
      <ErrorNotice error={tokens.error} action="load your tokens" />
      <ErrorNotice error={action.error} action="change your tokens" />
      {tokens.data && tokens.data.items.length > 0 ? (
        <table class="list" data-testid="tokens-table">
          <thead><tr><th scope="col">Name</th><th scope="col">Token</th><th scope="col">Created</th><th scope="col">Last used</th><th scope="col">State</th><th scope="col"><span class="sr-only">Actions</span></th></tr></thead>
          <tbody>
            {tokens.data.items.map((t) => (
              <tr key={t.id}>
                <th scope="row">{t.name}</th>
                <td><code>{t.prefix}…</code></td>
                <td>{dateTime(t.created_at)}</td>
                <td>{t.last_used_at ? dateTime(t.last_used_at) : "never"}</td>
                <td>{state(t)}</td>
                <td class="actions">
                  {t.revoked_at ? null : (
                    <button type="button" onClick={() => revoke(t.id, t.name)} disabled={action.busy}>Revoke</button>
                  )}
                </td>
              </tr>
            ))}
          </tbody>
        </table>
      ) : tokens.data ? <p class="muted">You have no tokens.</p> : null}
      <form class="inline-form" onSubmit={create} aria-label="New API token">
        <h3>New token</h3>
        <div class="row wrap">
          <div class={`field${nameProblem ? " invalid" : ""}`}>
            <label for="token-name">Name</label>
            <input id="token-name" value={name} autocomplete="off" placeholder="e.g. weekly export"
              onInput={(e) => setName(value(e))} />
            {nameProblem ? <div class="help"><span class="field-error">Name: {nameProblem}</span></div> : null}
          </div>
          <div class="field">
            <label for="token-days">Expires</label>
            <select id="token-days" value={days} onChange={(e) => setDays((e.currentTarget as HTMLSelectElement).value)}>
              <option value="30">in 30 days</option>
              <option value="90">in 90 days</option>
              <option value="366">in a year</option>
              <option value="never">never</option>
            </select>
          </div>
        </div>
        <button type="submit" class="primary" disabled={!name || Boolean(nameProblem) || action.busy}>Create token</button>
      </form>
    </section>
  );
}

interface Enrolment {
  secret: string;
  otpauth_uri: string;
  qr_svg: string;
}

function SecondFactor({ enabled }: { enabled: boolean }) {
  const action = useAction();
  const [password, setPassword] = useState("");
  const [code, setCode] = useState("");
  const [enrolment, setEnrolment] = useState<Enrolment | null>(null);
  const [message, setMessage] = useState<string | null>(null);

  const start = (event: Event) => {
    event.preventDefault();
    setMessage(null);
    void action.run(async () => {
      setEnrolment(await api.post("/api/v1/auth/totp/setup", { body: { current_password: password } }));
      setPassword("");
    });
  };
  const confirm = (event: Event) => {
    event.preventDefault();
    void action.run(async () => {
      await api.post("/api/v1/auth/totp/enable", { body: { code } });
      setEnrolment(null);
      setCode("");
      setMessage("The second factor is on: sign-in asks for a code from the app from now on.");
      await checkSession();
    });
  };
  const remove = (event: Event) => {
    event.preventDefault();
    void action.run(async () => {
      await api.post("/api/v1/auth/totp/disable", { body: { current_password: password, code } });
      setPassword("");
      setCode("");
      setMessage("The second factor is off.");
      await checkSession();
    });
  };

  const passwordField = (
    <div class="field">
      <label for="totp-password">Current password</label>
      <input id="totp-password" type="password" autocomplete="current-password" value={password}
        onInput={(e) => setPassword(value(e))} />
    </div>
  );
  const codeField = (
    <div class="field">
      <label for="totp-code">Code from the app</label>
      <input id="totp-code" inputMode="numeric" autocomplete="one-time-code" pattern={CODE_PATTERN} maxLength={6}
        value={code} onInput={(e) => setCode(value(e).trim())} />
    </div>
  );

  return (
    <section class="card" aria-labelledby="totp-title">
      <h2 id="totp-title">Second factor (one-time codes)</h2>
      <p>Status: <strong data-testid="totp-status">{enabled ? "on" : "off"}</strong></p>
      {message ? <p class="notice" role="status">{message}</p> : null}
      <ErrorNotice error={action.error} action="change the second factor" />
      {enabled ? (
        <form class="inline-form" onSubmit={remove} aria-label="Turn the second factor off">
          <div class="row wrap">{passwordField}{codeField}</div>
          <button type="submit" disabled={action.busy || !password || code.length !== 6}>Turn off</button>
        </form>
      ) : enrolment ? (
        <form class="inline-form" onSubmit={confirm} aria-label="Confirm the second factor">
          <p>Scan this code with an authenticator app (or type the key), then enter the code it shows.</p>
          <img src={enrolment.qr_svg} alt="QR code of the one-time-code key" width={200} height={200} data-testid="totp-qr" />
          <p>Key: <code data-testid="totp-secret">{enrolment.secret}</code></p>
          <div class="row wrap">{codeField}</div>
          <button type="submit" class="primary" disabled={action.busy || code.length !== 6}>Turn on</button>
        </form>
      ) : (
        <form class="inline-form" onSubmit={start} aria-label="Set up the second factor">
          <p class="muted">Sign-in will ask for a 6-digit code from an app on your phone as well as the password.</p>
          <div class="row wrap">{passwordField}</div>
          <button type="submit" disabled={action.busy || !password}>Set up</button>
        </form>
      )}
    </section>
  );
}

export function AccountPage() {
  const { user } = useAuth();
  if (!user) return null;
  return (
    <main class="page">
      <h1>Your account</h1>
      <p>
        Signed in as <strong>{user.username}</strong> ({user.role}){user.display_name ? ` — ${user.display_name}` : ""}.
      </p>
      <PasswordForm />
      <Tokens />
      {user.role === "admin" ? <SecondFactor enabled={user.totp_enabled} /> : null}
    </main>
  );
}
