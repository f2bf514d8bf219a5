/**
 * The live session: start, pause, resume, stop and an emergency stop that is always on screen;
 * live charts of the MCF (raw and filtered), desired and actual speed and the normal error;
 * elapsed time, cycles and cadence against the target in large type; the robot's 3-D view;
 * live parameter tuning, each change confirmed by the robot and marked on the charts'
 * timeline; safety events the moment they arrive, with their cause; banners when the robot or
 * the link to the server is lost.
 *
 * The charts draw from a bounded buffer once per animation frame (never through a Preact
 * render per message), so they keep up with the stream's full rate (≤ 60 samples/s).
 */
import { useEffect, useMemo, useRef, useState } from "preact/hooks";
import type uPlot from "uplot";
import { api, asApiError, type ApiError } from "../api/client";
import type { ParameterChange, SafetyEvent, Session } from "../api/types";
import { Chart, type Marker } from "../components/Chart";
import { EStopButton } from "../components/EStop";
import { ErrorNotice } from "../components/ErrorNotice";
import { NumberField } from "../components/NumberField";
import { PatientScreenLink } from "../components/PatientScreenLink";
import { canRunSessions, holdIdle, useAuth } from "../lib/auth";
import { field, numberProblem } from "../lib/fields";
import { DIRECTION_LABEL, MODE_LABEL, clock, num } from "../lib/format";
import { JointAngles } from "../components/JointAngles";
import { LatchNotice } from "../components/RobotState";
import { SafetyBanner, SafetyLine, type SafetyEventView } from "../components/SafetyNotice";
import type { SafetyText } from "../lib/safety";
import { LiveBuffer, LiveStream, wsUrl, type LinkState, type LiveEvent, type LiveMessage, type RobotStatus } from "../lib/live";
import { isLatched, isReady, laterStatus, noteSession, useLiveState } from "../lib/robots";
import { navigate } from "../lib/router";
import { isLive, phaseText, startBlocker, targetCadencePerMin, targetDurationS } from "../lib/sessions";
import { useAction, useApi } from "../lib/useApi";
import { currentSegment, currentSegmentText, plannedMarks, segmentName, type SegmentMark } from "../lib/segments";
import { PARAM_FIELDS, changeLabel, changeText, type ParamName } from "../lib/params";

const WINDOW_S = 30;
/** Whether the 3-D view is shown (a per-browser choice, remembered). */
const VIEW_PREF = "helrr.pref.view3d";
/** Telemetry phase codes (controller/states.py Phase) by name. */
const PHASES = ["warmup", "active", "cooldown", "approach", "passive", "assisted"];

interface SafetyItem extends SafetyEventView {
  key: string;
  fresh: boolean;
}

interface ChangeItem {
  key: string;
  /** The tick the robot applied it at (null while pending): the same change seen twice, by the
   * request's answer and by the stream's event, is one entry. */
  tick: number | null;
  time_s: number | null;
  text: string;
  state: "pending" | "applied" | "stored";
  sentAt: number;
}

function sameValues(a: Record<string, unknown>, b: Record<string, unknown>, keys: string[]): boolean {
  return keys.every((k) => Number(a[k]) === Number(b[k]) || a[k] === b[k]);
}

export function LiveSessionPage({ sessionId }: { sessionId: number }) {
  const { user } = useAuth();
  const clinical = canRunSessions(user);
  const loaded = useApi((signal) => api.get("/api/v1/sessions/{session_id}", { path: { session_id: sessionId }, signal }), [sessionId]);
  const [session, setSession] = useState<Session | null>(null);
  const [linkState, setLinkState] = useState<LinkState>("connecting");
  const [linkReason, setLinkReason] = useState<string | null>(null);
  /** When the session will be aborted unless its lost robot returns (the session stream's
   * `robot` message; null once it is back). */
  const [abortAt, setAbortAt] = useState<string | null>(null);
  const [viewAvailable, setViewAvailable] = useState(false);
  const [safety, setSafety] = useState<SafetyItem[]>([]);
  const [changes, setChanges] = useState<ChangeItem[]>([]);
  const [dropped, setDropped] = useState(0);
  /** The program's segment starts seen on the stream (segment events). */
  const [segmentMarks, setSegmentMarks] = useState<SegmentMark[]>([]);
  // The direction the pedal turns now: the plan's until a reversal or a segment sets another
  // (the newest by tick wins, whether it came with the stored events or on the stream).
  const [turned, setTurned] = useState<{ direction: "ccw" | "cw"; tick: number } | null>(null);
  const noteDirection = (direction: "ccw" | "cw" | null | undefined, tick: number) => {
    if (!direction) return;
    setTurned((current) => (current && current.tick >= tick ? current : { direction, tick }));
  };
  /** When the first segment began by the telemetry (the first sample past the approach): the
   * current segment until the segment events arrive (a page opened mid-session). */
  const [segmentsBeganS, setSegmentsBeganS] = useState<number | null>(null);
  const noteSegmentsBegan = (columns: Record<string, (number | null)[]>) => {
    const t = columns.t_s ?? [];
    const phase = columns.phase ?? [];
    const i = phase.findIndex((p, j) => p !== null && p !== undefined && p !== 3 && t[j] !== null && t[j] !== undefined);
    const at = i >= 0 ? t[i] : null;
    if (at !== null && at !== undefined) setSegmentsBeganS((known) => (known === null || at < known ? at : known));
  };
  const [endReason, setEndReason] = useState<string | null>(null);
  const [figures, setFigures] = useState({ t: null as number | null, cycles: null as number | null, cadence: null as number | null,
    phase: null as number | null, mcf: null as number | null, speed: null as number | null, error: null as number | null,
    pedal: null as [number, number, number, number] | null });

  const buffer = useRef(new LiveBuffer(WINDOW_S));
  /** Whether this page's stream was ever open: only then is a reconnect a lost connection. */
  const streamOpened = useRef(false);
  const dirty = useRef(false);
  const charts = useRef<uPlot[]>([]);
  const markers = useRef<Marker[]>([]);
  const chartsHost = useRef<HTMLElement>(null);
  const sessionRef = useRef<Session | null>(null);
  sessionRef.current = session;
  const markedTicks = useRef(new Set<number>());
  /** Put a change on the charts' timeline once, at the time the robot applied it. */
  const markChange = (tick: number, timeS: number, label: string) => {
    if (markedTicks.current.has(tick)) return;
    markedTicks.current.add(tick);
    markers.current.push({ x: timeS, label, color: "#2563eb" });
    dirty.current = true;
  };
  const command = useAction();
  const [showView, setShowView] = useState(() => localStorage.getItem(VIEW_PREF) === "shown");
  const toggleView = (shown: boolean) => {
    setShowView(shown);
    try {
      localStorage.setItem(VIEW_PREF, shown ? "shown" : "hidden");
    } catch {
      // Storage disabled: the choice lasts for this page only.
    }
  };

  // The session's record: every writer goes through laterStatus, so an answer overtaken by a
  // push (a Start answered after the fault it raced) never shows a stale status.
  const applySession = (next: Session) =>
    setSession((current) => ({ ...next, status: laterStatus(current?.status ?? null, next.status) as Session["status"] }));
  const applyStatus = (status: string, reason?: string | null) => {
    setSession((current) => (current ? { ...current, status: laterStatus(current.status, status) as Session["status"] } : current));
    if (reason) setEndReason(reason);
  };
  useEffect(() => {
    if (loaded.data) applySession(loaded.data);
  }, [loaded.data]);

  // The robot, from the one live state every page shares (pushed, refreshed on reconnect).
  const live = useLiveState();
  const robotIdKnown = session?.robot_id ?? loaded.data?.robot_id ?? null;
  const robot = robotIdKnown === null ? undefined : live.robots.get(robotIdKnown);
  const status: RobotStatus | null = robot?.online ? robot.status ?? null : null;
  // Session pushes seen by the shared stream (e.g. while this page's own stream reconnects).
  const pushed = live.sessions.get(sessionId);
  useEffect(() => {
    if (pushed) applyStatus(pushed.status, pushed.reason);
  }, [pushed?.status, pushed?.reason]);
  // After a reconnect of the shared stream, re-read the record: pushes may have been missed.
  useEffect(() => {
    if (live.generation > 1) loaded.reload();
  }, [live.generation]);

  // Hold the idle logoff while the robot may move.
  useEffect(() => {
    if (session && (session.status === "running" || session.status === "paused")) return holdIdle();
    return undefined;
  }, [session?.status]);

  // What happened before this page opened: stored parameter changes, safety events and
  // segment starts.
  useEffect(() => {
    void api.get("/api/v1/sessions/{session_id}/events", { path: { session_id: sessionId } })
      .then((answer) => {
        const stored: SegmentMark[] = [];
        for (const e of answer.items) {
          if (e.type === "direction") {
            noteDirection(e.direction, e.tick);
            if (!markedTicks.current.has(e.tick)) {
              markedTicks.current.add(e.tick);
              markers.current.push({ x: e.time_s, label: `⇄ ${DIRECTION_LABEL[e.direction] ?? e.direction}`, color: "#0891b2" });
              dirty.current = true;
            }
            continue;
          }
          if (e.type !== "segment") continue;
          noteDirection(e.direction, e.tick);
          stored.push({ index: e.index, training: e.training, label: e.label, direction: e.direction ?? null, time_s: e.time_s });
          if (!markedTicks.current.has(e.tick)) {
            markedTicks.current.add(e.tick);
            markers.current.push({ x: e.time_s, label: `▸ ${e.index + 1}. ${segmentName(e)}`, color: "#16a34a" });
            dirty.current = true;
          }
        }
        setSegmentMarks((marks) => [...marks, ...stored.filter((m) => !marks.some((k) => k.index === m.index))]);
      })
      .catch(() => undefined);
    void api.get("/api/v1/sessions/{session_id}/safety-events", { path: { session_id: sessionId }, query: { limit: 200 } })
      .then((answer) => setSafety((items) => mergeSafety(items, answer.items.map(safetyFromStored))))
      .catch(() => undefined);
    void api.get("/api/v1/sessions/{session_id}/parameter-changes", { path: { session_id: sessionId }, query: { limit: 200 } })
      .then((answer) => {
        setChanges((items) => [...answer.items.filter((c) => !items.some((i) => i.tick === c.tick)).map(changeFromStored), ...items]);
        for (const c of answer.items) markChange(c.tick, c.time_s, changeLabel(c.before, c.after));
      })
      .catch(() => undefined);
  }, [sessionId]);

  const robotId = session?.robot_id ?? null;
  useEffect(() => {
    if (robotId === null) return;
    void api.get("/api/v1/robots/{robot_id}/link", { path: { robot_id: robotId } })
      .then((link) => setViewAvailable(link.view_available ?? false))
      .catch(() => setViewAvailable(false));
  }, [robotId, robot?.online, robot?.view_port]);

  // The live stream.
  useEffect(() => {
    let history: Promise<void> | null = null;
    const queued: Record<string, (number | null)[]>[] = [];
    const addTelemetry = (columns: Record<string, (number | null)[]>) => {
      noteSegmentsBegan(columns);
      if (history) queued.push(columns);
      else if (buffer.current.add(columns) > 0) dirty.current = true;
    };
    const onEvent = (event: LiveEvent, text?: SafetyText) => {
      if (event.kind === "safety" && event.safety) {
        const item: SafetyItem = {
          key: `${event.tick}-${event.safety.kind}`, time_s: event.time_s, kind: event.safety.kind,
          message: event.safety.message, value: event.safety.value ?? null, threshold: event.safety.threshold ?? null, fresh: true, text,
        };
        setSafety((items) => mergeSafety(items, [item]));
        markers.current.push({ x: event.time_s, label: `⚠ ${event.safety.kind}`, color: "#dc2626" });
        dirty.current = true;
      } else if (event.kind === "segment" && event.segment) {
        const mark: SegmentMark = { index: event.segment.index, training: event.segment.training, label: event.segment.label ?? "",
          direction: event.segment.direction ?? null, time_s: event.time_s };
        setSegmentMarks((marks) => (marks.some((m) => m.index === mark.index) ? marks : [...marks, mark]));
        noteDirection(mark.direction, event.tick);
        if (!markedTicks.current.has(event.tick)) {
          markedTicks.current.add(event.tick);
          markers.current.push({ x: event.time_s, label: `▸ ${mark.index + 1}. ${segmentName(mark)}`, color: "#16a34a" });
          dirty.current = true;
        }
      } else if (event.kind === "direction" && event.direction) {
        const { direction } = event.direction;
        noteDirection(direction, event.tick);
        if (!markedTicks.current.has(event.tick)) {
          markedTicks.current.add(event.tick);
          markers.current.push({ x: event.time_s, label: `⇄ ${DIRECTION_LABEL[direction] ?? direction}`, color: "#0891b2" });
          dirty.current = true;
        }
      } else if (event.kind === "parameter_change" && event.parameter_change) {
        const change = event.parameter_change;
        const text = changeText(change.before, change.after);
        markChange(event.tick, event.time_s, changeLabel(change.before, change.after));
        setChanges((items) => {
          if (items.some((c) => c.tick === event.tick)) return items;
          const keys = Object.keys(change.after).filter((k) => change.before[k] !== change.after[k]);
          const pending = items.find((c) => c.state === "pending");
          const match = pending && sameValues(change.after, pendingAfter.current.get(pending.key) ?? {}, keys);
          if (match && pending) {
            return items.map((c) => (c === pending ? { ...c, state: "applied", tick: event.tick, time_s: event.time_s, text } : c));
          }
          return [...items, { key: `ev-${event.seq}`, tick: event.tick, time_s: event.time_s, text: `${text} (${change.source})`, state: "applied", sentAt: Date.now() }];
        });
      }
    };
    const onMessage = (message: LiveMessage) => {
      switch (message.type) {
        case "hello": {
          const s = message.session;
          if (!s) break;
          setSession((current) => (current ? { ...current, status: laterStatus(current.status, s.status as string) as Session["status"], params_current: (s.params_current as Session["params_current"]) ?? current.params_current } : current));
          if (message.robot?.online) setAbortAt(null);
          const lastTick = typeof s.last_tick === "number" ? s.last_tick : null;
          const period = typeof s.period_s === "number" ? s.period_s : 0.002;
          if (lastTick !== null && buffer.current.length === 0) {
            history = loadRecent(sessionId, lastTick, period, message.every)
              .then((columns) => {
                if (columns) {
                  buffer.current.add(columns);
                  noteSegmentsBegan(columns);
                }
              })
              .catch(() => undefined)
              .finally(() => {
                history = null;
                for (const columns of queued.splice(0)) buffer.current.add(columns);
                dirty.current = true;
              });
          }
          break;
        }
        case "telemetry":
          addTelemetry(message.columns);
          break;
        case "event":
          onEvent(message.event, message.text);
          break;
        case "session":
          noteSession({ session_id: message.session_id, status: message.status, reason: message.reason });
          applyStatus(message.status, message.reason);
          break;
        case "robot":
          setAbortAt(message.online ? null : message.abort_at ?? null);
          break;
        case "dropped":
          setDropped((n) => n + message.messages);
          break;
        default:
          break;
      }
    };
    const stream = new LiveStream(wsUrl(`/api/v1/sessions/${sessionId}/live`), {
      onMessage,
      onLink: (state, reason) => {
        if (state === "open") streamOpened.current = true;
        setLinkState(state);
        setLinkReason(reason);
      },
    });
    return () => stream.close();
  }, [sessionId]);

  // One draw per animation frame when new samples arrived.
  useEffect(() => {
    let frame = 0;
    let lastFigures = 0;
    const tick = (now: number) => {
      frame = requestAnimationFrame(tick);
      if (!dirty.current) return;
      dirty.current = false;
      const c = buffer.current.columns;
      const data: uPlot.AlignedData[] = [
        [c.t_s, c.mcf_raw_n, c.mcf_filtered_n] as uPlot.AlignedData,
        [c.t_s, c.desired_speed_mm_s, c.speed_mm_s] as uPlot.AlignedData,
        [c.t_s, c.error_mm, c.v_n_mm_s] as uPlot.AlignedData,
      ];
      charts.current.forEach((chart, i) => {
        const d = data[i];
        if (d) chart.setData(d);
      });
      chartsHost.current?.setAttribute("data-samples", String(buffer.current.total));
      if (now - lastFigures > 250) {
        lastFigures = now;
        setFigures(currentFigures(buffer.current));
      }
    };
    frame = requestAnimationFrame(tick);
    return () => cancelAnimationFrame(frame);
  }, []);

  if (loaded.error) return <main class="page"><ErrorNotice error={loaded.error} action="load the session" /></main>;
  if (!session) return <main class="page"><p aria-busy="true">Loading…</p></main>;

  const run = (name: "start" | "pause" | "resume" | "stop" | "reverse" | "reset") =>
    void command.run(async () => {
      const paths = {
        start: "/api/v1/sessions/{session_id}/start",
        pause: "/api/v1/sessions/{session_id}/pause",
        resume: "/api/v1/sessions/{session_id}/resume",
        stop: "/api/v1/sessions/{session_id}/stop",
        reverse: "/api/v1/sessions/{session_id}/reverse",
        reset: "/api/v1/sessions/{session_id}/reset",
      } as const;
      const answer = await api.post(paths[name], { path: { session_id: session.id } });
      applySession(answer.session);
      if (name === "start") buffer.current.clear();
    });
  const stopEarly = () => {
    // Ending a session early cannot be undone (Pause can): ask first.
    if (window.confirm(`End session ${session.id} now? It is stored as it is and cannot be resumed.`)) run("stop");
  };

  const robotState = robot?.online ? robot.state ?? null : null;
  const latched = isLatched(robot);
  // While the server is unreachable the robot's state is unknown: nothing may be started on it
  // (the emergency stop stays enabled: it is tried whatever the state).
  const connectionLost = ((linkState === "lost" || linkState === "connecting") && streamOpened.current) || live.link === "lost";
  const ready = isReady(robot) && !connectionLost;
  const isLiveSession = isLive(session.status);
  const target = targetCadencePerMin(session);
  // The robot's status counts its own time and cycles: only this session's are shown.
  const ours = status !== null && status.session_id === String(session.id);
  const elapsed = figures.t ?? (ours ? status.time_s : null);
  const cycles = figures.cycles ?? (ours ? status.cycles : null);
  const targetS = targetDurationS(session);
  const remaining = targetS !== null && elapsed !== null ? Math.max(0, targetS - elapsed) : null;
  const phaseIndex = figures.phase ?? null;
  const phase = phaseText(session.status, robotState, phaseIndex !== null ? PHASES[phaseIndex] ?? null : (ours ? status.phase ?? null : null));
  const cadenceOk = figures.cadence !== null && Math.abs(figures.cadence - target) <= 0.15 * target;
  const fresh = safety.filter((s) => s.fresh);
  const planSegments = session.segments ?? [];
  const marksNow = segmentMarks.length > 0 || segmentsBeganS === null ? segmentMarks : plannedMarks(planSegments, segmentsBeganS);
  const segmentNow = planSegments.length > 0 && elapsed !== null && isLiveSession ? currentSegment(marksNow, planSegments, elapsed) : null;

  return (
    <main class="page live-page">
      <div class="live-bar">
        <div class="live-bar-row">
          <section class="controls" aria-label="Session controls">
            {clinical && session.status === "planned" ? (
              <button type="button" class="primary big" onClick={() => run("start")} disabled={command.busy || !ready}
                title={ready ? undefined : connectionLost ? "No connection to the server" : startBlocker(robot)}>▶ Start</button>
            ) : null}
            {clinical && session.status === "planned" && !ready && !latched ? (
              <span class="muted" data-testid="start-blocked">{connectionLost ? "No connection to the server." : startBlocker(robot)}</span>
            ) : null}
            {clinical && session.status === "running" ? (
              <button type="button" class="big" onClick={() => run("pause")} disabled={command.busy || connectionLost}>❚❚ Pause</button>
            ) : null}
            {clinical && session.status === "running" && session.mode === "motomed" ? (
              // The robot slows the pedal to rest, turns the direction and goes on in the segment.
              <button type="button" class="big" onClick={() => run("reverse")} disabled={command.busy || connectionLost}
                title="Slow the pedal to a stop, then pedal the other way" data-testid="reverse-direction">⇄ Reverse direction</button>
            ) : null}
            {clinical && session.status === "paused" ? (
              <button type="button" class="primary big" onClick={() => run("resume")} disabled={command.busy || connectionLost}>▶ Resume</button>
            ) : null}
            {clinical && (session.status === "running" || session.status === "paused") ? (
              <button type="button" class="big stop" onClick={stopEarly} disabled={command.busy || connectionLost}>■ Stop</button>
            ) : null}
            {!isLiveSession ? (
              <div class="ended" role="status" data-testid="session-ended">
                Session {session.status}{endReason ? `: ${endReason}` : ""}.{" "}
                {clinical && !session.has_questionnaire ? (
                  <button type="button" class="primary big" onClick={() => navigate(`/sessions/${session.id}/questionnaire`)}>Answer the questionnaire</button>
                ) : null}
                <button type="button" class="big" onClick={() => navigate(`/sessions/${session.id}/report`)}>Open the report</button>
              </div>
            ) : null}
            {command.busy ? <span aria-busy="true">Waiting for the robot…</span> : null}
            <ErrorNotice error={command.error} action="send the command" />
          </section>
          {session.robot_id !== null ? (
            <EStopButton robotId={session.robot_id} robotName={session.robot_name} sessionId={isLiveSession ? session.id : undefined} />
          ) : null}
        </div>
        <div class="live-banners" aria-live="assertive">
          {connectionLost ? (
            <div class="banner danger" role="alert" data-testid="banner-link">
              Connection to the server lost — reconnecting… The robot keeps its own safety checks; use the robot's hardware stop if needed.
            </div>
          ) : null}
          {linkState === "closed" ? (
            <div class="banner danger" role="alert">Live stream refused: {linkReason}. <a href={`/login?next=/sessions/${session.id}/live`}>Sign in again</a>.</div>
          ) : null}
          {robot && !robot.online && live.link === "open" && session.robot_id !== null ? (
            <div class="banner danger" role="alert" data-testid="banner-robot">
              Robot {session.robot_name ?? robot.name ?? ""} is offline: its link to the server is lost.
              {abortAt && isLiveSession ? ` The session will be aborted at ${new Date(abortAt).toLocaleTimeString()} unless it returns.` : ""}
            </div>
          ) : null}
          {latched ? (
            <div class="banner danger" data-testid="banner-latched">
              <LatchNotice robot={robot} />
            </div>
          ) : null}
          {fresh.map((item) => (
            <SafetyBanner event={item} key={item.key}>
              <button type="button" class="link" onClick={() => setSafety((items) => items.map((s) => (s.key === item.key ? { ...s, fresh: false } : s)))}>
                Dismiss
              </button>
            </SafetyBanner>
          ))}
        </div>
      </div>

      <div class="page-title">
        <h1>
          Session {session.id} · {session.subject_code}
        </h1>
        <span class={`status big status-${session.status}`} data-testid="session-status">{session.status}</span>
      </div>
      <p class="muted">
        {MODE_LABEL[session.mode]}
        {session.direction ? (
          <span data-testid="session-direction">, {DIRECTION_LABEL[turned?.direction ?? session.direction]}</span>
        ) : ""} · robot {session.robot_name ?? "none"}
        {robotState ? ` (${robotState})` : ""} · stream {linkState}
        {dropped ? ` · ${dropped} live messages skipped (slow connection)` : ""}
      </p>

      <section class="readouts" aria-label="Session figures">
        <div class="readout"><span class="label">Elapsed</span><span class="value" data-testid="elapsed">{clock(elapsed)}</span></div>
        <div class="readout" data-testid="remaining">
          <span class="label">Time remaining{targetS !== null ? ` of ${clock(targetS)}` : ""}</span>
          <span class="value">{remaining !== null && isLiveSession ? clock(remaining) : targetS === null ? "no target" : "—"}</span>
          {targetS !== null && elapsed !== null ? (
            <div class="progress" role="progressbar" aria-label="Session progress" aria-valuemin={0} aria-valuemax={Math.round(targetS)}
              aria-valuenow={Math.round(Math.min(elapsed, targetS))}>
              <span style={{ width: `${Math.min(100, (100 * elapsed) / targetS)}%` }} />
            </div>
          ) : null}
        </div>
        <div class="readout"><span class="label">Cycles</span><span class="value" data-testid="cycles">{cycles ?? "—"}{session.cycle_target ? <small> / {session.cycle_target}</small> : null}</span></div>
        <div class={`readout ${figures.cadence === null ? "" : cadenceOk ? "ok" : "off"}`}>
          <span class="label" title="rpm: pedal cycles per minute">Cadence (rpm)</span>
          <span class="value">{num(figures.cadence, 1)} <small>target {num(target, 1)}</small></span>
        </div>
        <div class="readout"><span class="label">Phase</span><span class="value small" data-testid="phase">{phase}</span></div>
        {planSegments.length > 0 ? (
          <div class="readout"><span class="label">Segment</span>
            <span class="value small segment-now" data-testid="current-segment"
              data-source={segmentMarks.length > 0 ? "events" : "planned"}>
              {segmentNow ? currentSegmentText(segmentNow) : `${planSegments.length} segments planned`}
            </span>
          </div>
        ) : null}
        <div class="readout"><span class="label">MCF</span><span class="value">{num(figures.mcf ?? (ours ? status.mcf_n : null), 0, "N")}</span></div>
        <div class="readout secondary"><span class="label">Pedal speed</span><span class="value">{num(figures.speed ?? (ours ? status.speed_mm_s : null), 0, "mm/s")}</span></div>
        <div class="readout"><span class="label">Error</span><span class="value">{num(figures.error ?? (ours ? status.error_mm : null), 1, "mm")}</span></div>
        <JointAngles leg={session.leg ?? null} pedal={figures.pedal ? [figures.pedal[2], figures.pedal[3]] : null} />
      </section>


      <div class="live-grid">
        <section class="live-charts" ref={chartsHost} data-samples="0" data-testid="live-charts" aria-label="Live charts">
          <Chart title="Contact force (MCF)" xLabel="time (s)" yLabel="N" markers={markers} height={190}
            series={[{ label: "raw (N)", stroke: "#9ca3af", width: 1 }, { label: "filtered (N)", stroke: "#dc2626", width: 2 }]}
            onReady={(u) => (charts.current[0] = u)} testId="chart-mcf" />
          <Chart title="Speed along the path" xLabel="time (s)" yLabel="mm/s" markers={markers} height={190}
            series={[{ label: "desired |V_t| (mm/s)", stroke: "#2563eb", width: 2 }, { label: "actual (mm/s)", stroke: "#059669", width: 2 }]}
            onReady={(u) => (charts.current[1] = u)} testId="chart-speed" />
          <Chart title="Normal error" xLabel="time (s)" yLabel="mm" y2Label="V_n (mm/s)" markers={markers} height={190}
            series={[{ label: "signed error (mm)", stroke: "#7c3aed", width: 2 }, { label: "V_n (mm/s)", stroke: "#f59e0b", width: 1, scale: "y2" }]}
            onReady={(u) => (charts.current[2] = u)} testId="chart-error" />
        </section>
        <aside class="live-side">
          {clinical && isLiveSession ? (
            <Tuning session={session} onSent={(item, after) => { pendingAfter.current.set(item.key, after); setChanges((c) => [...c, item]); }}
              onStored={(key, change) => {
                setSession((current) => (current ? { ...current, params_current: change.after } : current));
                // A running or paused session's change is answered once the robot applied it.
                const applied = session.status !== "planned";
                if (applied) markChange(change.tick, change.time_s, changeLabel(change.before, change.after));
                setChanges((items) => {
                  const seen = applied && items.some((c) => c.tick === change.tick && c.key !== key);
                  if (seen) return items.filter((c) => c.key !== key);
                  return items.map((c) => (c.key === key
                    ? { ...c, text: changeText(change.before, change.after), state: applied ? "applied" : "stored",
                        tick: applied ? change.tick : null, time_s: applied ? change.time_s : null }
                    : c));
                });
              }}
              onFailed={(key) => setChanges((items) => items.filter((c) => c.key !== key))} />
          ) : null}
          {clinical && isLiveSession ? <PatientScreenLink sessionId={session.id} /> : null}
          <section class="card" aria-label="Parameter changes">
            <h2>Parameter changes</h2>
            {changes.length === 0 ? <p class="empty">None yet.</p> : (
              <ol class="timeline" data-testid="param-timeline">
                {changes.map((c) => (
                  <li key={c.key} class={c.state} data-state={c.state}>
                    <span class="when">{c.time_s !== null ? `${num(c.time_s, 1)} s` : "—"}</span> {c.text}{" "}
                    <span class="badge">{c.state === "pending" ? (!isLiveSession ? "not confirmed by the robot" : Date.now() - c.sentAt > 5000 ? "not confirmed by the robot yet" : "waiting for the robot…") : c.state === "applied" ? "applied by the robot" : "stored (applies at start)"}</span>
                  </li>
                ))}
              </ol>
            )}
          </section>
          <section class="card" aria-label="Safety events">
            <h2>Safety events</h2>
            {safety.length === 0 ? <p class="empty">None.</p> : (
              <ol class="timeline" data-testid="safety-list">
                {safety.map((s) => <li key={s.key}><SafetyLine event={s} /></li>)}
              </ol>
            )}
          </section>
        </aside>
        <section class={`card view3d${showView ? " open" : ""}`} aria-label="3-D view">
          <div class="card-title">
            <h2>3-D view</h2>
            {session.robot_id !== null && viewAvailable && clinical ? (
              <button type="button" onClick={() => toggleView(!showView)} aria-pressed={showView} data-testid="toggle-view3d">
                {showView ? "Hide the 3-D view" : "Show the 3-D view"}
              </button>
            ) : null}
          </div>
          {session.robot_id !== null && viewAvailable && clinical ? (
            showView ? (
              <iframe src={`/robots/${session.robot_id}/view/`} title={`3-D view of robot ${session.robot_name ?? ""}`} data-testid="view3d" />
            ) : (
              <p class="muted">
                The robot's 3-D view draws in this browser; without graphics acceleration it can slow this page down,
                so it opens on request.
              </p>
            )
          ) : (
            <p class="empty">{!clinical ? "The 3-D view is for admins and therapists." : robot?.online ? "This robot has no 3-D view." : "The 3-D view appears when the robot is online."}</p>
          )}
        </section>
      </div>
    </main>
  );
}

// Values sent with each pending change, to recognise the robot's confirmation.
const pendingAfter = { current: new Map<string, Record<string, unknown>>() };

function Tuning(props: {
  session: Session;
  onSent: (item: ChangeItem, after: Record<string, unknown>) => void;
  onStored: (key: string, change: ParameterChange) => void;
  onFailed: (key: string) => void;
}) {
  const current = props.session.params_current as Record<string, unknown>;
  const currentKey = PARAM_FIELDS.map((f) => String(current[f.name])).join("|");
  const initial = useMemo(() => Object.fromEntries(PARAM_FIELDS.map((f) => [f.name, String(current[f.name] ?? "")])) as Record<ParamName, string>, [currentKey]);
  const [values, setValues] = useState<Record<string, string>>(initial);
  // A change applied from elsewhere (the 3-D view's panel, another browser) shows here too.
  useEffect(() => setValues(initial), [initial]);
  const [error, setError] = useState<ApiError | null>(null);
  const [busy, setBusy] = useState(false);
  const changed = PARAM_FIELDS.filter((f) => values[f.name] !== undefined && Number(values[f.name]) !== Number(current[f.name]));
  const invalid = PARAM_FIELDS.some((f) => numberProblem(field("FPVCParams", f.name), values[f.name] ?? "", true));
  const server = error?.fieldMessages() ?? {};

  const apply = async (event: Event) => {
    event.preventDefault();
    if (invalid || changed.length === 0) return;
    const params = Object.fromEntries(changed.map((f) => [f.name, Number(values[f.name])]));
    const key = `sent-${Date.now()}`;
    props.onSent({ key, tick: null, time_s: null, text: changeText(current, { ...current, ...params }), state: "pending", sentAt: Date.now() }, params);
    setBusy(true);
    setError(null);
    try {
      const change = await api.post("/api/v1/sessions/{session_id}/parameters", { path: { session_id: props.session.id }, body: { params } });
      props.onStored(key, change);
    } catch (exc) {
      setError(asApiError(exc));
      props.onFailed(key);
    } finally {
      setBusy(false);
    }
  };

  return (
    <form class="card tuning" onSubmit={(e) => void apply(e)} aria-label="Live parameter tuning" noValidate>
      <h2>Tune parameters</h2>
      <div class="row wrap">
        {PARAM_FIELDS.map((f) => (
          <NumberField label={f.label} symbol={f.symbol} unit={f.unit} explain={f.explain} name={`live.${f.name}`} schema={field("FPVCParams", f.name)} required
            value={values[f.name] ?? ""} onInput={(v) => setValues((vs) => ({ ...vs, [f.name]: v }))} serverError={server[`params.${f.name}`]} />
        ))}
      </div>
      <ErrorNotice error={error} action="change the parameters" />
      <button type="submit" class="primary" disabled={busy || invalid || changed.length === 0}>
        {busy ? "Sending…" : changed.length ? `Apply ${changed.length} change${changed.length > 1 ? "s" : ""}` : "No changes"}
      </button>
    </form>
  );
}

function safetyFromStored(e: SafetyEvent): SafetyItem {
  return { key: `${e.tick}-${e.kind}`, time_s: e.time_s, kind: e.kind, message: e.message, value: e.value ?? null, threshold: e.threshold ?? null, fresh: false, text: e.text };
}

function changeFromStored(c: ParameterChange): ChangeItem {
  return { key: `stored-${c.id}`, tick: c.tick, time_s: c.time_s, text: changeText(c.before, c.after), state: "applied", sentAt: Date.parse(c.created_at) };
}

function mergeSafety(items: SafetyItem[], more: SafetyItem[]): SafetyItem[] {
  const seen = new Set(items.map((i) => i.key));
  return [...items, ...more.filter((m) => !seen.has(m.key))].sort((a, b) => a.time_s - b.time_s);
}

function currentFigures(buffer: LiveBuffer) {
  const c = buffer.columns;
  const t = buffer.latest("t_s");
  const cycles = buffer.latest("cycles");
  let cadence: number | null = null;
  const n = c.t_s.length;
  if (t !== null && cycles !== null && n > 1) {
    const t0 = c.t_s[0] ?? t;
    const c0 = c.cycles[0] ?? cycles;
    const span = t - t0;
    // The cadence over the charts' window (up to 30 s); from the start while shorter.
    if (span >= 20) cadence = ((cycles - c0) * 60) / span;
    else if (cycles > 0 && t > 0) cadence = (cycles * 60) / t;
  }
  return {
    t,
    cycles,
    cadence,
    phase: buffer.latest("phase"),
    mcf: buffer.latest("mcf_filtered_n"),
    speed: buffer.latest("speed_mm_s"),
    error: buffer.latest("error_mm"),
    pedal: buffer.latestPedal,
  };
}

async function loadRecent(sessionId: number, lastTick: number, periodS: number, every: number): Promise<Record<string, (number | null)[]> | null> {
  const fromTick = Math.max(0, lastTick - Math.round(WINDOW_S / periodS));
  try {
    const window = await api.get("/api/v1/sessions/{session_id}/telemetry", {
      path: { session_id: sessionId },
      query: {
        from_tick: fromTick, to_tick: lastTick, every,
        columns: ["t_s", "pedal_x_mm", "pedal_y_mm", "pedal_z_mm", "mcf_raw_n", "mcf_filtered_n", "v_t_mm_s", "v_n_mm_s", "error_mm", "cycles", "phase"],
      },
    });
    return window.columns as Record<string, (number | null)[]>;
  } catch (exc) {
    console.warn("recent telemetry not loaded:", asApiError(exc).message);
    return null;
  }
}
