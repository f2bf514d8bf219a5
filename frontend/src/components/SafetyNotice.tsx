/**
 * A safety event as therapists read it: what happened and what to do in plain words, the
 * technical code and figures folded underneath (the record keeps them). Used for the live
 * page's banners and timeline and the report's table.
 */
import type { ComponentChildren } from "preact";
import { num } from "../lib/format";
import { safetyDisplay, type SafetyText } from "../lib/safety";

export interface SafetyEventView {
  time_s: number;
  kind: string;
  message: string;
  value: number | null;
  threshold: number | null;
  text?: SafetyText | null;
}

function show(e: SafetyEventView) {
  return safetyDisplay(e.kind, e.message, e.value, e.threshold, e.text);
}

/** A banner for an event that just happened; `children` holds its actions (Dismiss, …). */
export function SafetyBanner({ event, children }: { event: SafetyEventView; children?: ComponentChildren }) {
  const d = show(event);
  return (
    <div class="banner warning" role="alert" data-testid="safety-alert" data-kind={event.kind}>
      <strong>{d.title}</strong> at {num(event.time_s, 1)} s — {d.happened} <span data-testid="safety-todo">What to do: {d.todo}</span>
      <details class="technical">
        <summary>Technical details</summary>
        <code>{d.technical}</code>
      </details>
      {children}
    </div>
  );
}

/** One line of a timeline of safety events. */
export function SafetyLine({ event }: { event: SafetyEventView }) {
  const d = show(event);
  return (
    <span data-kind={event.kind}>
      <span class="when">{num(event.time_s, 1)} s</span> <strong>{d.title}</strong>: {d.happened} <em>{d.todo}</em>{" "}
      <small class="technical" title="technical details">({d.technical})</small>
    </span>
  );
}

/** The title of an event (for a latched banner that names its cause). */
export function safetyTitle(event: SafetyEventView): string {
  return show(event).title;
}
