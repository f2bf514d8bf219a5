/**
 * Sign-in: username and password; the API's refusal (wrong password, lockout) shown as it is.
 * An account with a second factor is asked for its one-time code when the API names
 * `totp_code` as missing; the code field then stays until the sign-in succeeds.
 */
import { useState } from "preact/hooks";
import { ApiError, api } from "../api/client";
import { ErrorNotice } from "../components/ErrorNotice";
import { setUser, takeSignOutReason } from "../lib/auth";
import { useAction } from "../lib/useApi";

export function LoginPage() {
  const [username, setUsername] = useState("");
  const [password, setPassword] = useState("");
  const [code, setCode] = useState("");
  const [needsCode, setNeedsCode] = useState(false);
  const [reason] = useState(takeSignOutReason);
  const action = useAction();

  const submit = (event: Event) => {
    event.preventDefault();
    void action.run(async () => {
      try {
        const body = needsCode ? { username, password, totp_code: code } : { username, password };
        const user = await api.post("/api/v1/auth/login", { body });
        setPassword("");
        setCode("");
        setUser(user);
      } catch (exc) {
        if (exc instanceof ApiError && "totp_code" in exc.fieldMessages()) {
          setNeedsCode(true);
          if (!needsCode) return; // first ask: show the field rather than an error
        }
        if (needsCode) setCode("");
        throw exc;
      }
    });
  };

  return (
    <main class="login-page">
      <form class="login-card" onSubmit={submit} aria-labelledby="login-title">
        <h1 id="login-title">HE-LRR Studio</h1>
        <p class="muted">Sign in to plan and run training sessions.</p>
        {reason ? <p class="notice" role="status">{reason}</p> : null}
        <div class="field">
          <label for="login-username">Username</label>
          <input
            id="login-username"
            name="username"
            autocomplete="username"
            autoFocus
            required
            value={username}
            onInput={(e) => setUsername((e.currentTarget as HTMLInputElement).value)}
          />
        </div>
        <div class="field">
          <label for="login-password">Password</label>
          <input
            id="login-password"
            name="password"
            type="password"
            autocomplete="current-password"
            required
            value={password}
            onInput={(e) => setPassword((e.currentTarget as HTMLInputElement).value)}
          />
        </div>
        {needsCode ? (
          <div class="field">
            <label for="login-code">One-time code</label>
            <input
              id="login-code"
              name="totp_code"
              inputMode="numeric"
              autocomplete="one-time-code"
              pattern="[0-9]{6}"
              maxLength={6}
              required
              autoFocus
              value={code}
              onInput={(e) => setCode((e.currentTarget as HTMLInputElement).value.trim())}
            />
            <div class="help">The 6-digit code your authenticator app shows now.</div>
          </div>
        ) : null}
        <ErrorNotice error={action.error} action="sign in" />
        <button type="submit" class="primary big" disabled={action.busy}>
          {action.busy ? "Signing in…" : "Sign in"}
        </button>
      </form>
    </main>
  );
}
