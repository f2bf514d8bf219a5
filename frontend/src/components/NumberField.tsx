/**
 * A labelled number input checked against the backend's constraint for the field (from the
 * OpenAPI schema): the allowed range is shown beside the unit, and a refused value is marked
 * with the reason before the form can be submitted. With a `symbol`, the label is the plain
 * name and the symbol and unit its subtitle ("Effort needed to start moving — F_i, N"); an
 * `explain` text shows on hover or focus and is read with the field.
 */
import { useMemo } from "preact/hooks";
import type { FieldSchema } from "../api/fieldTypes";
import { numberProblem, rangeText } from "../lib/fields";

let nextId = 0;

export interface NumberFieldProps {
  label: string;
  unit?: string;
  schema: FieldSchema;
  value: string;
  onInput: (value: string) => void;
  required?: boolean;
  step?: string;
  name: string;
  serverError?: string | undefined;
  hint?: string;
  disabled?: boolean;
  /** The paper's symbol, shown with the unit under the plain-name label. */
  symbol?: string;
  /** A sentence on what the value does, shown on hover or focus. */
  explain?: string;
}

export function NumberField(props: NumberFieldProps) {
  const id = useMemo(() => `f-${props.name.replace(/[^A-Za-z0-9_-]/g, "-")}-${++nextId}`, [props.name]);
  const problem = numberProblem(props.schema, props.value, props.required ?? false);
  const message = problem ?? props.serverError ?? null;
  const range = rangeText(props.schema);
  return (
    <div class={`field${message ? " invalid" : ""}${props.explain ? " explained" : ""}`}>
      <label for={id}>
        {props.label}
        {props.symbol ? (
          <span class="field-symbol"> — {props.symbol}{props.unit ? `, ${props.unit}` : ""}</span>
        ) : props.unit ? <span class="unit"> ({props.unit})</span> : null}
      </label>
      {props.explain ? <span id={`${id}-explain`} class="field-explain" role="tooltip">{props.explain}</span> : null}
      <input
        id={id}
        name={props.name}
        type="number"
        inputMode="decimal"
        step={props.step ?? "any"}
        min={props.schema.minimum ?? props.schema.exclusiveMinimum}
        max={props.schema.maximum ?? props.schema.exclusiveMaximum}
        value={props.value}
        disabled={props.disabled}
        aria-invalid={message ? "true" : "false"}
        aria-describedby={props.explain ? `${id}-explain ${id}-help` : `${id}-help`}
        title={props.explain}
        onInput={(event) => props.onInput((event.currentTarget as HTMLInputElement).value)}
      />
      <div id={`${id}-help`} class="help">
        {message ? (
          <span class="field-error" role="status">
            {props.label}: {message}
            {range ? ` (allowed ${range})` : ""}
          </span>
        ) : (
          <span>
            {range ? `allowed ${range}` : ""}
            {props.hint ? `${range ? " · " : ""}${props.hint}` : ""}
          </span>
        )}
      </div>
    </div>
  );
}

/** The value of a number field, or null when empty (the caller validated it first). */
export function parseNumber(text: string): number | null {
  const trimmed = text.trim();
  return trimmed === "" ? null : Number(trimmed);
}

/** The text of a number for an input (empty for null). */
export function numberText(value: number | null | undefined): string {
  return value === null || value === undefined ? "" : String(value);
}
