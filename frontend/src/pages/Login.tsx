/** Sign-in: username and password; the API's refusal (wrong password, lockout) shown as it is. */
import { useState } from "preact/hooks";
import { api } from "../api/client";
import { ErrorNotice } from "../components/ErrorNotice";
import { setUser, takeSignOutReason } from "../lib/auth";
import { useAction } from "../lib/useApi";

export function LoginPage() {
  const [username, setUsername] = useState("");
  const [password, setPassword] = useState("");
  const [reason] = useState(takeSignOutReason);
  const action = useAction();

  const submit = (event: Event) => {
    event.preventDefault();
    void action.run(async () => {
      const user = await api.post("/api/v1/auth/login", { body: { username, password } });
      setPassword("");
      setUser(user);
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
        <ErrorNotice error={action.error} action="sign in" />
        <button type="submit" class="primary big" disabled={action.busy}>
          {action.busy ? "Signing in…" : "Sign in"}
        </button>
      </form>
    </main>
  );
}
