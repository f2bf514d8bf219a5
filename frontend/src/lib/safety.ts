/**
 * How a safety event is shown: the plain words the backend attaches (controller/safety_texts.py,
 * carried by the API's `text` and the live stream's `text`) first, the technical code and
 * figures after them. The UI keeps no wording of its own, only a fallback for an event that
 * arrived without words (an older backend).
 */
import { num } from "./format";

export interface SafetyText {
  title: string;
  happened: string;
  todo: string;
}

export interface SafetyDisplay extends SafetyText {
  /** The record's own terms: the code, its one-line figures, value and threshold. */
  technical: string;
}

export function safetyDisplay(
  kind: string,
  message: string,
  value: number | null,
  threshold: number | null,
  text: SafetyText | null | undefined,
): SafetyDisplay {
  const figures = value !== null ? ` (value ${num(value, 1)}${threshold !== null ? `, threshold ${num(threshold, 1)}` : ""})` : "";
  const technical = `${kind}: ${message}${figures}`;
  if (text) return { ...text, technical };
  return {
    title: `Safety event (${kind})`,
    happened: message,
    todo: "Check the patient and the robot.",
    technical,
  };
}
