/**
 * The patient's screen (`/patient#token=hlp_…`), on a second screen or a tablet, with no
 * sign-in: the view-only token in the address's fragment reads one session's live stream
 * (backend/api/routes/patient_view.py) and nothing else. Large, high-contrast figures readable
 * from 3 m: the patient's effort as a marker over the FPVC map's bands (dead zone, green linear
 * band, stronger, spasm), cadence against its target, time left, and one encouraging goal. No
 * controls, except a stop request where the therapist allowed it and the device can be touched.
 */
import { useEffect, useRef, useState } from "preact/hooks";
import type { MapParams } from "../lib/fpvc";
import { clock, num } from "../lib/format";
import { LiveStream, wsUrl, type LinkState, type LiveMessage } from "../lib/live";
import { BAR, ZONE_TEXT, bandsOf, cadenceRpm, cadenceVerdict, effortZone, scalePosition, type Bands } from "../lib/patientScreen";
import { targetCadencePerMin, targetDurationS } from "../lib/sessions";

const SUBPROTOCOL = "helrr.patient-view";
const WINDOW_S = 30;
const REFRESH_MS = 150;

interface ScreenSession {
  id: number;
  status: string;
  mode: "motomed" | "cpm";
  params_current: Record<string, number>;
  duration_target_s: number | null;
  cycle_target: number | null;
  program: { warmup_s?: number | null; cooldown_s?: number | null };
  spasm_threshold_n: number | null;
}

interface Figures {
  t: number | null;
  force: number | null;
  cycles: number | null;
  rpm: number | null;
  speed: number | null;
}

const EMPTY: Figures = { t: null, force: null, cycles: null, rpm: null, speed: null };

function tokenFromHash(): string | null {
  const params = new URLSearchParams(location.hash.replace(/^#/, ""));
  const token = params.get("token");
  return token && token.startsWith("hlp_") ? token : null;
}

/** Whether this device can be touched or clicked (a wall TV usually cannot). */
function canPoint(): boolean {
  return !window.matchMedia?.("(any-pointer: none)").matches;
}

function mapParams(p: Record<string, number>): MapParams {
  return { f_i_n: p.f_i_n ?? 10, k_l_mm_per_n_s: p.k_l_mm_per_n_s ?? 7.5, v_lm_mm_s: p.v_lm_mm_s ?? 70, v_max_mm_s: p.v_max_mm_s ?? 150 };
}

function statusLine(status: string): string | null {
  if (status === "planned") return "Get ready — your session starts soon";
  if (status === "paused") return "Paused — take a rest";
  if (status === "completed") return "Session over — well done!";
  if (status === "aborted" || status === "fault") return "The session has stopped — your therapist is with you";
  return null;
}

export function PatientScreenPage() {
  const [token] = useState(tokenFromHash);
  const [session, setSession] = useState<ScreenSession | null>(null);
  const [allowStop, setAllowStop] = useState(false);
  const [link, setLink] = useState<LinkState>("connecting");
  const [closedReason, setClosedReason] = useState<string | null>(null);
  const [figures, setFigures] = useState<Figures>(EMPTY);
  const [asking, setAsking] = useState(false);
  const [stopNote, setStopNote] = useState<string | null>(null);
  const samples = useRef({ t: [] as number[], cycles: [] as number[], force: null as number | null, speed: null as number | null, statusT: null as number | null });
  const dirty = useRef(false);
  const sessionId = useRef<number | null>(null);

  useEffect(() => {
    document.title = "Your exercise — HE-LRR Studio";
    if (!token) return undefined;
    const onMessage = (message: LiveMessage | { type: "hello"; session: ScreenSession; allow_stop: boolean }) => {
      const s = samples.current;
      switch (message.type) {
        case "hello": {
          const hello = message as unknown as { session: ScreenSession; allow_stop: boolean };
          sessionId.current = hello.session.id;
          setSession(hello.session);
          setAllowStop(hello.allow_stop);
          break;
        }
        case "telemetry": {
          const c = message.columns;
          const t = c.t_s ?? [];
          for (let i = 0; i < t.length; i++) {
            const ti = t[i];
            const ci = c.cycles?.[i];
            if (ti === null || ti === undefined || ci === null || ci === undefined) continue;
            const last = s.t[s.t.length - 1];
            if (last !== undefined && ti <= last) continue;
            s.t.push(ti);
            s.cycles.push(ci);
            s.force = c.mcf_filtered_n?.[i] ?? null;
            const vt = c.v_t_mm_s?.[i];
            s.speed = vt === null || vt === undefined ? null : Math.abs(vt);
          }
          const newest = s.t[s.t.length - 1];
          if (newest !== undefined) {
            let cut = 0;
            while (cut < s.t.length && (s.t[cut] as number) < newest - WINDOW_S) cut++;
            if (cut > 0) { s.t.splice(0, cut); s.cycles.splice(0, cut); }
          }
          dirty.current = true;
          break;
        }
        case "status":
          if (message.status.session_id === String(sessionId.current)) {
            s.statusT = message.status.time_s;
            dirty.current = true;
          }
          break;
        case "session":
          setSession((current) => (current ? { ...current, status: message.status } : current));
          break;
        default:
          break;
      }
    };
    const stream = new LiveStream(wsUrl("/api/v1/patient-view/live"), {
      onMessage: onMessage as (message: LiveMessage) => void,
      onLink: (state, reason) => {
        setLink(state);
        if (state === "closed") setClosedReason(reason);
      },
    }, [SUBPROTOCOL, token]);
    const timer = window.setInterval(() => {
      if (!dirty.current) return;
      dirty.current = false;
      const s = samples.current;
      setFigures({
        t: s.t[s.t.length - 1] ?? s.statusT,
        force: s.force,
        cycles: s.cycles[s.cycles.length - 1] ?? null,
        rpm: cadenceRpm(s.t, s.cycles),
        speed: s.speed,
      });
    }, REFRESH_MS);
    return () => {
      stream.close();
      window.clearInterval(timer);
    };
  }, [token]);

  if (!token) {
    return (
      <main class="patient-screen patient-message" data-testid="patient-closed">
        <p>This screen needs the link your therapist gives you.</p>
      </main>
    );
  }
  const ended = session !== null && ["completed", "aborted", "fault"].includes(session.status);
  if (closedReason !== null || ended) {
    const line = session ? statusLine(session.status) : null;
    return (
      <main class="patient-screen patient-message" data-testid="patient-closed">
        <p class="patient-goal">{ended && line ? line : "This screen is closed"}</p>
        {closedReason && !ended ? <p class="patient-reason">{closedReason}</p> : null}
      </main>
    );
  }
  if (!session) {
    return <main class="patient-screen patient-message"><p aria-busy="true">Connecting…</p></main>;
  }

  const bands = bandsOf(mapParams(session.params_current), session.spasm_threshold_n);
  const zone = effortZone(figures.force, bands);
  const targetRpm = targetCadencePerMin(session);
  const verdict = cadenceVerdict(figures.rpm, targetRpm);
  const totalS = targetDurationS({ duration_target_s: session.duration_target_s, program: session.program as Record<string, unknown> });
  const left = totalS !== null && figures.t !== null ? Math.max(0, totalS - figures.t) : null;
  const line = statusLine(session.status);
  const goal = line ?? (zone ? ZONE_TEXT[zone] : ZONE_TEXT.green);

  const askStop = async () => {
    setStopNote("Stopping…");
    try {
      const response = await fetch("/api/v1/patient-view/stop", { method: "POST", headers: { Authorization: `Bearer ${token}` } });
      const body = (await response.json().catch(() => ({}))) as { detail?: string };
      setStopNote(response.ok ? "Stopping — your therapist has been told" : body.detail ?? `Not stopped (${response.status})`);
    } catch {
      setStopNote("No connection — call your therapist");
    } finally {
      setAsking(false);
    }
  };

  return (
    <main class="patient-screen" data-testid="patient-screen" data-status={session.status}>
      <h1 class={`patient-goal zone-${zone ?? "none"}`} data-testid="patient-goal" aria-live="polite">{goal}</h1>
      {link !== "open" ? <p class="patient-reason" role="status">Reconnecting…</p> : null}
      <EffortBar bands={bands} force={figures.force} zone={zone} />
      <section class="patient-figures" aria-label="Your figures">
        <div class={`patient-figure cadence-${verdict ?? "none"}`} data-testid="patient-cadence">
          <span class="patient-label">Pace</span>
          <span class="patient-value">{num(figures.rpm, 1)} <small>rpm</small></span>
          <span class="patient-sub" data-testid="patient-cadence-target">
            target {num(targetRpm, 0)} rpm{verdict === "slow" ? " · a little faster" : verdict === "fast" ? " · a little slower" : verdict === "ok" ? " · just right" : ""}
          </span>
          <span class="patient-sub">pedal {num(figures.speed, 0, "mm/s")}</span>
        </div>
        <div class="patient-figure" data-testid="patient-time-left">
          <span class="patient-label">Time left</span>
          <span class="patient-value">{left !== null ? clock(left) : totalS !== null ? clock(totalS) : "—"}</span>
          {totalS !== null ? (
            <div class="patient-progress" role="progressbar" aria-label="Session progress" aria-valuemin={0} aria-valuemax={Math.round(totalS)} aria-valuenow={Math.round(Math.min(figures.t ?? 0, totalS))}>
              <span style={{ width: `${Math.min(100, (100 * (figures.t ?? 0)) / totalS)}%` }} />
            </div>
          ) : null}
        </div>
        <div class="patient-figure" data-testid="patient-cycles">
          <span class="patient-label">Cycles</span>
          <span class="patient-value">{figures.cycles ?? 0}{session.cycle_target ? <small> / {session.cycle_target}</small> : null}</span>
        </div>
      </section>
      {allowStop && canPoint() && (session.status === "running" || session.status === "paused") ? (
        <div class="patient-stop-area">
          {asking ? (
            <div class="patient-confirm" role="alertdialog" aria-label="Stop the exercise?">
              <span>Stop the exercise?</span>
              <button type="button" class="patient-stop" onClick={() => void askStop()}>Yes, stop</button>
              <button type="button" class="patient-cancel" onClick={() => setAsking(false)}>No, go on</button>
            </div>
          ) : (
            <button type="button" class="patient-stop" data-testid="patient-stop" onClick={() => setAsking(true)}>■ I want to stop</button>
          )}
          {stopNote ? <p class="patient-reason" role="status" data-testid="patient-stop-note">{stopNote}</p> : null}
        </div>
      ) : null}
    </main>
  );
}

function EffortBar({ bands, force, zone }: { bands: Bands; force: number | null; zone: string | null }) {
  const pct = (x: number) => `${100 * x}%`;
  const strongEnd = bands.spasmN !== null ? BAR.spasm : 1;
  const at = force === null || !Number.isFinite(force) ? null : scalePosition(force, bands);
  return (
    <section class="effort" aria-label="Your effort">
      <div class="effort-bar" data-testid="effort-bar">
        <span class="band band-rest" style={{ left: "0%", width: pct(BAR.start) }} />
        <span class="band band-green" style={{ left: pct(BAR.start), width: pct(BAR.greenEnd - BAR.start) }} />
        <span class="band band-strong" style={{ left: pct(BAR.greenEnd), width: pct(strongEnd - BAR.greenEnd) }} />
        {bands.spasmN !== null ? <span class="band band-spasm" style={{ left: pct(BAR.spasm), right: "0" }} /> : null}
        {at !== null ? (
          <span class="effort-marker" data-testid="effort-marker" data-zone={zone ?? ""} style={{ left: pct(at) }} />
        ) : null}
      </div>
      <div class="effort-legend" aria-hidden="true">
        <span style={{ left: pct(BAR.start / 2) }}>rest</span>
        <span style={{ left: pct((BAR.start + BAR.greenEnd) / 2) }} class="legend-green">green band</span>
        <span style={{ left: pct((BAR.greenEnd + strongEnd) / 2) }}>too strong</span>
      </div>
    </section>
  );
}
