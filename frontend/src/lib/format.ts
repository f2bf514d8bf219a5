/** Display formatting shared by the pages: numbers with units, times, dates. */

export function num(value: number | null | undefined, digits = 1, unit = ""): string {
  if (value === null || value === undefined || !Number.isFinite(value)) return "—";
  const text = value.toFixed(digits);
  return unit ? `${text} ${unit}` : text;
}

/** Seconds as m:ss (or h:mm:ss). */
export function clock(seconds: number | null | undefined): string {
  if (seconds === null || seconds === undefined || !Number.isFinite(seconds) || seconds < 0) return "—";
  const s = Math.floor(seconds);
  const h = Math.floor(s / 3600);
  const m = Math.floor((s % 3600) / 60);
  const rest = String(s % 60).padStart(2, "0");
  return h > 0 ? `${h}:${String(m).padStart(2, "0")}:${rest}` : `${m}:${rest}`;
}

export function dateTime(iso: string | null | undefined): string {
  if (!iso) return "—";
  const d = new Date(iso);
  if (Number.isNaN(d.getTime())) return iso;
  return d.toLocaleString(undefined, {
    year: "numeric", month: "short", day: "numeric", hour: "2-digit", minute: "2-digit",
  });
}

export function dateOnly(iso: string | null | undefined): string {
  if (!iso) return "—";
  const d = new Date(iso);
  return Number.isNaN(d.getTime()) ? iso : d.toLocaleDateString(undefined, {
    year: "numeric", month: "short", day: "numeric",
  });
}

export const MODE_LABEL: Record<string, string> = { motomed: "MOTomed (circle)", cpm: "CPM (line)" };
export const DIRECTION_LABEL: Record<string, string> = {
  ccw: "counter-clockwise", cw: "clockwise",
};
export const STATUS_LABEL: Record<string, string> = {
  planned: "planned", running: "running", paused: "paused", completed: "completed",
  aborted: "aborted", fault: "fault",
};
