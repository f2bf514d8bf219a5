/**
 * The live session stream: the browser's WebSocket to /api/v1/sessions/{id}/live (messages
 * documented in backend/api/routes/live.py), reconnected with backoff when it drops, and the
 * bounded buffer of decimated samples the live charts draw from.
 */
import type { SafetyText } from "./safety";

export type LiveMessage =
  | { type: "hello"; session: Record<string, unknown>; robot: RobotPresence | null; columns: string[]; every: number }
  | { type: "hello"; robots: RobotPresence[]; session?: undefined }
  | { type: "telemetry"; session_id: number; seq: number; period_s: number; every: number; n_samples: number; columns: Record<string, (number | null)[]> }
  | { type: "event"; session_id: number; event: LiveEvent; text?: SafetyText }
  | { type: "session"; session_id: number; status: string; reason?: string | null }
  | { type: "status"; robot_id?: number; status: RobotStatus }
  | ({ type: "robot" } & RobotPresence)
  | { type: "dropped"; messages: number }
  | { type: "pong" };

export interface RobotStatus {
  state: string;
  phase?: string | null;
  session_id?: string | null;
  tick: number;
  time_s: number;
  pedal_mm: [number, number, number];
  error_mm: number;
  speed_mm_s: number;
  mcf_n: number;
  cycles: number;
  overruns: number;
  dropped_samples: number;
}

export interface RobotPresence {
  robot_id: number;
  name?: string;
  online: boolean;
  state?: string | null;
  session_id?: string | null;
  status?: RobotStatus | null;
  view_port?: number | null;
  /** While latched in fault or estop: the safety event that latched it. */
  cause?: RobotCause | null;
  grace_s?: number | null;
  abort_at?: string | null;
}

export interface RobotCause {
  state: string;
  kind: string;
  message: string;
  session_id?: string | null;
  time_s?: number | null;
}

export interface LiveEvent {
  seq: number;
  tick: number;
  time_s: number;
  kind: "state" | "parameter_change" | "safety" | "segment" | "direction";
  state?: string | null;
  previous_state?: string | null;
  parameter_change?: {
    before: Record<string, unknown>;
    after: Record<string, unknown>;
    source: string;
    changed_by?: string | null;
    request_id?: string | null;
  } | null;
  safety?: { kind: string; value?: number | null; threshold?: number | null; message: string } | null;
  /** A segment of a segmented program began (controller.session.SegmentSpec). */
  segment?: { index: number; training: "passive" | "active_assisted" | "active"; direction?: "ccw" | "cw" | null; label?: string } | null;
  /** A MOTomed session's direction reversed. */
  direction?: { direction: "ccw" | "cw"; cause: "therapist" | "spasm" } | null;
}

export type LinkState = "connecting" | "open" | "lost" | "closed";

export interface StreamHandlers {
  onMessage: (message: LiveMessage) => void;
  onLink: (state: LinkState, reason: string | null) => void;
}

const PING_MS = 20_000;
const MAX_BACKOFF_MS = 5000;

/** A WebSocket that reconnects until `close()`; a 1008 refusal (not signed in) is final. */
export class LiveStream {
  private socket: WebSocket | null = null;
  private closed = false;
  private backoffMs = 250;
  private retryTimer: number | null = null;
  private pingTimer: number | null = null;

  /** `protocols`: WebSocket subprotocols to offer (the patient screen's token travels so). */
  constructor(private readonly url: string, private readonly handlers: StreamHandlers, private readonly protocols?: string[]) {
    this.connect();
  }

  private connect(): void {
    if (this.closed) return;
    this.handlers.onLink("connecting", null);
    const socket = this.protocols ? new WebSocket(this.url, this.protocols) : new WebSocket(this.url);
    this.socket = socket;
    socket.onopen = () => {
      this.backoffMs = 250;
      this.handlers.onLink("open", null);
      this.pingTimer = window.setInterval(() => {
        if (socket.readyState === WebSocket.OPEN) socket.send('{"type":"ping"}');
      }, PING_MS);
    };
    socket.onmessage = (event: MessageEvent<string>) => {
      let message: LiveMessage;
      try {
        message = JSON.parse(event.data) as LiveMessage;
      } catch {
        return;
      }
      this.handlers.onMessage(message);
    };
    socket.onclose = (event: CloseEvent) => {
      if (this.pingTimer !== null) window.clearInterval(this.pingTimer);
      this.pingTimer = null;
      if (this.closed) return;
      if (event.code === 1008) {
        this.closed = true;
        this.handlers.onLink("closed", event.reason || "the server refused the live stream");
        return;
      }
      this.handlers.onLink("lost", event.reason || null);
      this.retryTimer = window.setTimeout(() => this.connect(), this.backoffMs);
      this.backoffMs = Math.min(MAX_BACKOFF_MS, this.backoffMs * 2);
    };
  }

  close(): void {
    this.closed = true;
    if (this.retryTimer !== null) window.clearTimeout(this.retryTimer);
    if (this.pingTimer !== null) window.clearInterval(this.pingTimer);
    this.socket?.close();
  }
}

/** The WebSocket URL of an API path on this page's origin. */
export function wsUrl(path: string): string {
  const scheme = location.protocol === "https:" ? "wss:" : "ws:";
  return `${scheme}//${location.host}${path}`;
}

/** Columns the live charts keep, plus the derived actual pedal speed. */
export const LIVE_COLUMNS = [
  "t_s",
  "mcf_raw_n",
  "mcf_filtered_n",
  "desired_speed_mm_s",
  "v_n_mm_s",
  "speed_mm_s",
  "error_mm",
  "cycles",
  "phase",
] as const;
export type LiveColumn = (typeof LIVE_COLUMNS)[number];

/**
 * The last `windowS` seconds of samples, column by column (plain arrays, which uPlot takes as
 * they are). The actual pedal speed is the path length between consecutive samples over their
 * time step (mm/s); the telemetry has positions, not a measured pedal speed. The desired speed
 * is |V_t| (v_t_mm_s is signed along the path's +tangent).
 */
export class LiveBuffer {
  readonly columns: Record<LiveColumn, (number | null)[]>;
  total = 0;
  private lastPedal: [number, number, number, number] | null = null;

  constructor(readonly windowS: number) {
    this.columns = Object.fromEntries(LIVE_COLUMNS.map((c) => [c, [] as (number | null)[]])) as Record<
      LiveColumn,
      (number | null)[]
    >;
  }

  /** Append a telemetry message's samples; returns how many were added. */
  add(columns: Record<string, (number | null)[]>): number {
    const t = columns.t_s ?? [];
    const x = columns.pedal_x_mm ?? [];
    const y = columns.pedal_y_mm ?? [];
    const z = columns.pedal_z_mm ?? [];
    const times = this.columns.t_s;
    let added = 0;
    for (let i = 0; i < t.length; i++) {
      const ti = t[i];
      if (ti === null || ti === undefined) continue;
      const last = times.length > 0 ? times[times.length - 1] : null;
      // A reconnect may replay samples already shown; keep time strictly increasing.
      if (last !== null && last !== undefined && ti <= last) continue;
      for (const name of LIVE_COLUMNS) {
        if (name === "speed_mm_s") continue;
        if (name === "desired_speed_mm_s") {
          const vt = columns.v_t_mm_s?.[i];
          this.columns[name].push(vt === null || vt === undefined ? null : Math.abs(vt));
          continue;
        }
        this.columns[name].push(columns[name]?.[i] ?? null);
      }
      const xi = x[i], yi = y[i], zi = z[i];
      let speed: number | null = null;
      if (xi != null && yi != null && zi != null) {
        if (this.lastPedal && ti > this.lastPedal[0]) {
          const [t0, x0, y0, z0] = this.lastPedal;
          speed = Math.hypot(xi - x0, yi - y0, zi - z0) / (ti - t0);
        }
        this.lastPedal = [ti, xi, yi, zi];
      }
      this.columns.speed_mm_s.push(speed);
      added += 1;
    }
    this.total += added;
    this.trim();
    return added;
  }

  private trim(): void {
    const times = this.columns.t_s;
    const newest = times[times.length - 1];
    if (newest === null || newest === undefined) return;
    let cut = 0;
    while (cut < times.length && (times[cut] ?? newest) < newest - this.windowS) cut++;
    // Cut in batches: shifting every column on every sample would cost O(n) each time.
    if (cut > 64 || (cut > 0 && cut > times.length / 8)) {
      for (const name of LIVE_COLUMNS) this.columns[name].splice(0, cut);
    }
  }

  get length(): number {
    return this.columns.t_s.length;
  }

  /** The newest pedal position [t, x, y, z] (s, mm), null before one arrived. */
  get latestPedal(): [number, number, number, number] | null {
    return this.lastPedal ? [...this.lastPedal] : null;
  }

  latest(name: LiveColumn): number | null {
    const column = this.columns[name];
    return column.length ? (column[column.length - 1] ?? null) : null;
  }

  clear(): void {
    for (const name of LIVE_COLUMNS) this.columns[name].length = 0;
    this.lastPedal = null;
  }
}
