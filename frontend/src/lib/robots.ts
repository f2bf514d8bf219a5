/**
 * The one place the UI learns what robots and sessions are doing now: the `/api/v1/robots/live`
 * stream (backend/api/routes/live.py). Its `hello` is a full snapshot of every robot, sent on
 * every (re)connect; `robot` messages push each robot's state, status and latch cause as they
 * change; `session` messages push every session's status changes. Every page that shows a
 * robot or a session (the header's e-stop pills, the plan page, the live page, the sessions
 * list) reads from here, so a Reset, an e-stop, a fault or a Stop shows everywhere within one
 * push, without a reload.
 *
 * The stream is open while a page uses it (a signed-in page: the header always does) and
 * reconnects with backoff; `generation` counts the snapshots received, so a page re-reads its
 * REST data when it changes (after a reconnect it may have missed pushes).
 */
import { useEffect, useState } from "preact/hooks";
import { LiveStream, wsUrl, type LinkState, type RobotPresence } from "./live";

/** What a session status push says. */
export interface SessionChange {
  session_id: number;
  status: string;
  reason?: string | null;
}

export interface LiveState {
  /** Every registered robot by id, as last pushed. */
  robots: ReadonlyMap<number, RobotPresence>;
  /** The stream's link: "open" once a snapshot arrived. */
  link: LinkState;
  /** Snapshots received so far (0 before the first). */
  generation: number;
  /** The latest pushed status of each session seen changing since the page loaded. */
  sessions: ReadonlyMap<number, SessionChange>;
}

type Listener = (state: LiveState) => void;
type SessionListener = (change: SessionChange) => void;

const listeners = new Set<Listener>();
const sessionListeners = new Set<SessionListener>();
let state: LiveState = { robots: new Map(), link: "closed", generation: 0, sessions: new Map() };
let stream: LiveStream | null = null;
let closeTimer: number | null = null;

function publish(next: Partial<LiveState>): void {
  state = { ...state, ...next };
  for (const listener of listeners) listener(state);
}

function onMessage(message: { type: string } & Record<string, unknown>): void {
  if (message.type === "hello" && Array.isArray(message.robots)) {
    const robots = new Map<number, RobotPresence>();
    for (const robot of message.robots as RobotPresence[]) robots.set(robot.robot_id, robot);
    publish({ robots, link: "open", generation: state.generation + 1 });
  } else if (message.type === "robot") {
    const robot = message as unknown as RobotPresence;
    const robots = new Map(state.robots);
    // Presence messages carry the whole picture; keep the name a bare offline notice may omit.
    robots.set(robot.robot_id, { ...robot, name: robot.name ?? state.robots.get(robot.robot_id)?.name });
    publish({ robots });
  } else if (message.type === "session") {
    noteSession(message as unknown as SessionChange);
  }
}

function open(): void {
  if (closeTimer !== null) {
    window.clearTimeout(closeTimer);
    closeTimer = null;
  }
  if (stream !== null) return;
  stream = new LiveStream(wsUrl("/api/v1/robots/live"), {
    onMessage: (message) => onMessage(message as unknown as { type: string } & Record<string, unknown>),
    onLink: (link) => {
      // "open" is announced by the snapshot, not the socket: until then nothing is known.
      // While reconnecting the link flips between "connecting" and "lost": both are lost.
      if (link === "connecting" && state.generation > 0) publish({ link: "lost" });
      else if (link !== "open") publish({ link });
      if (link === "closed") stream = null;
    },
  });
}

function release(): void {
  if (listeners.size > 0 || sessionListeners.size > 0 || closeTimer !== null) return;
  // Across a page change the next page subscribes at once: keep the socket for a moment.
  closeTimer = window.setTimeout(() => {
    closeTimer = null;
    if (listeners.size > 0 || sessionListeners.size > 0) return;
    stream?.close();
    stream = null;
    publish({ link: "closed" });
  }, 2000);
}

/**
 * A session's status change from any push (this stream or a session's own stream): remembered
 * and told to the pages listening.
 */
export function noteSession(change: SessionChange): void {
  const current = state.sessions.get(change.session_id);
  const status = laterStatus(current?.status ?? null, change.status);
  if (current && status === current.status && change.reason === current.reason) return;
  const sessions = new Map(state.sessions);
  sessions.set(change.session_id, { ...change, status });
  publish({ sessions });
  for (const listener of sessionListeners) listener({ ...change, status });
}

const ENDED = new Set(["completed", "aborted", "fault"]);

/**
 * The status to show when `incoming` arrives while `current` is shown: an ended session never
 * comes back to life and nothing returns to "planned", whatever order the answers and pushes
 * arrive in (a command's answer may be overtaken by the fault it raced).
 */
export function laterStatus(current: string | null, incoming: string): string {
  if (current === null) return incoming;
  if (ENDED.has(current)) return current;
  if (incoming === "planned" && current !== "planned") return current;
  return incoming;
}

/** The live state; re-renders the caller on every change. */
export function useLiveState(): LiveState {
  const [value, setValue] = useState<LiveState>(state);
  useEffect(() => {
    listeners.add(setValue);
    open();
    setValue(state);
    return () => {
      listeners.delete(setValue);
      release();
    };
  }, []);
  return value;
}

/** One robot's presence (undefined until the first snapshot or when it is not registered). */
export function useRobot(robotId: number | null | undefined): RobotPresence | undefined {
  const live = useLiveState();
  return robotId === null || robotId === undefined ? undefined : live.robots.get(robotId);
}

/** Call `listener` on every session status push (for lists that show statuses). */
export function useSessionChanges(listener: SessionListener): void {
  useEffect(() => {
    sessionListeners.add(listener);
    open();
    return () => {
      sessionListeners.delete(listener);
      release();
    };
  }, [listener]);
}

/** The states that hold a robot until a reset. */
export function isLatched(robot: Pick<RobotPresence, "online" | "state"> | undefined): boolean {
  return !!robot && robot.online && (robot.state === "fault" || robot.state === "estop");
}

/** A robot that is moving or may move: running or paused with a session. */
export function isActive(robot: Pick<RobotPresence, "online" | "state">): boolean {
  return robot.online && (robot.state === "running" || robot.state === "paused");
}

/** A robot a session can start on now: ready, or stopped after its last session
 * (controller/states.py: READY and STOPPED take START). */
export function isReady(robot: Pick<RobotPresence, "online" | "state"> | undefined): boolean {
  return !!robot && robot.online && (robot.state === "ready" || robot.state === "stopped");
}

/** The plain name of a robot's state for a badge. */
export function robotStateText(robot: RobotPresence | undefined): string {
  if (!robot) return "unknown";
  if (!robot.online) return "offline";
  if (robot.state === "estop") return "EMERGENCY STOP";
  if (robot.state === "fault") return "FAULT";
  if (robot.state === "idle") return "online · getting ready";
  if (robot.state === "stopped") return "online · ready (last session stopped)";
  return `online · ${robot.state ?? "connecting"}`;
}
