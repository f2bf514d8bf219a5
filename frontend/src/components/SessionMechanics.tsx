/**
 * The patient's mechanical output over the session's active phase: mean power (W, force ×
 * pedal speed) and work (J), from every stored sample (GET /sessions/{id}/mechanics).
 */
import { api } from "../api/client";
import { num } from "../lib/format";
import { useApi } from "../lib/useApi";
import { ErrorNotice } from "./ErrorNotice";

export function SessionMechanics({ sessionId }: { sessionId: number }) {
  const loaded = useApi((signal) => api.get("/api/v1/sessions/{session_id}/mechanics", { path: { session_id: sessionId }, signal }), [sessionId]);
  const m = loaded.data;
  return (
    <section class="card mechanics" aria-label="Mechanical output" data-testid="mechanics">
      <h2>Mechanical output (active phase)</h2>
      <ErrorNotice error={loaded.error} action="compute the mechanical output" />
      {m ? (
        <dl class="facts">
          <div><dt title="force × pedal speed, averaged over the active time">Mean power</dt><dd data-testid="mean-power">{num(m.mean_power_w, 2, "W")}</dd></div>
          <div><dt title="force × distance the pedal moved, summed">Work</dt><dd data-testid="work">{num(m.work_j, 0, "J")}</dd></div>
          <div><dt>Active time covered</dt><dd>{num(m.active_s, 0, "s")}</dd></div>
        </dl>
      ) : loaded.loading ? <p aria-busy="true">Computing…</p> : null}
    </section>
  );
}
