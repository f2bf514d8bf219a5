/**
 * The live page's card for the patient's screen: open one (a link and its QR code, carrying a
 * view-only token bound to this session, backend/api/routes/patient_view.py) and close every
 * open one. The token works until it expires, until closed here, or until the session ends.
 */
import { useState } from "preact/hooks";
import { api } from "../api/client";
import type { Schemas } from "../api/client";
import { dateTime } from "../lib/format";
import { useAction } from "../lib/useApi";
import { ErrorNotice } from "./ErrorNotice";

type Issued = Schemas["PatientViewPublic"];

export function PatientScreenLink({ sessionId }: { sessionId: number }) {
  const [issued, setIssued] = useState<Issued | null>(null);
  const [minutes, setMinutes] = useState(60);
  const [allowStop, setAllowStop] = useState(true);
  const [closed, setClosed] = useState<string | null>(null);
  const action = useAction();

  const open = () =>
    void action.run(async () => {
      const answer = await api.post("/api/v1/sessions/{session_id}/patient-view", {
        path: { session_id: sessionId }, body: { minutes, allow_stop: allowStop },
      });
      setIssued(answer);
      setClosed(null);
    });
  const close = () =>
    void action.run(async () => {
      const answer = await api.delete("/api/v1/sessions/{session_id}/patient-view", { path: { session_id: sessionId } });
      setIssued(null);
      setClosed(`${answer.revoked} patient-screen link${answer.revoked === 1 ? "" : "s"} closed: the screens opened with ${answer.revoked === 1 ? "it" : "them"} go dark.`);
    });

  return (
    <section class="card patient-link" aria-label="Patient screen" data-testid="patient-link">
      <h2>Patient screen</h2>
      <p class="muted">
        A view for the patient on a second screen or tablet: effort against the green band, pace, time left. It shows
        this session only, and stops working when the session ends.
      </p>
      {issued ? (
        <div class="patient-issued">
          <img src={issued.qr_svg} alt="QR code of the patient screen's link" data-testid="patient-qr" width={180} height={180} />
          <div>
            <p>
              Scan the code with the tablet, or open{" "}
              <a href={issued.url} target="_blank" rel="noopener noreferrer" data-testid="patient-url">the patient screen</a>{" "}
              on a second screen.
            </p>
            <p class="muted">
              Works until {dateTime(issued.expires_at)}{issued.allow_stop ? "; the patient can ask for a stop." : "; no stop button."}
            </p>
            <input class="patient-url-text" readOnly value={issued.url} aria-label="Patient screen link" onFocus={(e) => (e.currentTarget as HTMLInputElement).select()} />
          </div>
        </div>
      ) : (
        <div class="row wrap">
          <label>
            Link works for{" "}
            <select value={String(minutes)} onChange={(e) => setMinutes(Number((e.currentTarget as HTMLSelectElement).value))}>
              <option value="30">30 min</option>
              <option value="60">1 hour</option>
              <option value="120">2 hours</option>
            </select>
          </label>
          <label class="check">
            <input type="checkbox" checked={allowStop} onChange={(e) => setAllowStop((e.currentTarget as HTMLInputElement).checked)} />
            The patient may ask for a stop
          </label>
        </div>
      )}
      <div class="row">
        <button type="button" class="primary" onClick={open} disabled={action.busy}>
          {issued ? "New link" : "Open a patient screen"}
        </button>
        <button type="button" onClick={close} disabled={action.busy}>Close patient screens</button>
      </div>
      {closed ? <p role="status" data-testid="patient-closed-note">{closed}</p> : null}
      <ErrorNotice error={action.error} action="open the patient screen" />
    </section>
  );
}
