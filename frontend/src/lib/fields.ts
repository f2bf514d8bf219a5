/**
 * Form values checked against the backend's own constraints (from its OpenAPI schema, see
 * api/fields.gen.ts), so an out-of-range value is refused before submission with the reason.
 */
import type { FieldSchema } from "../api/fieldTypes";
import { FIELDS } from "../api/fields.gen";

export type ModelName = keyof typeof FIELDS;

/** The schema of one property of a request model; throws on a name the schema lacks. */
export function field(model: ModelName, name: string): FieldSchema {
  const properties = FIELDS[model].properties as Record<string, FieldSchema>;
  const schema = properties[name];
  if (!schema) throw new Error(`${model} has no field ${name}`);
  return schema;
}

function fmt(value: number): string {
  return Number.isInteger(value) ? String(value) : String(Number(value.toPrecision(6)));
}

/** The allowed range of a numeric field in words, e.g. "0–100" or "> 0, ≤ 50". */
export function rangeText(schema: FieldSchema): string {
  const parts: string[] = [];
  const { minimum, maximum, exclusiveMinimum, exclusiveMaximum } = schema;
  if (minimum !== undefined && maximum !== undefined) return `${fmt(minimum)}–${fmt(maximum)}`;
  if (exclusiveMinimum !== undefined) parts.push(`> ${fmt(exclusiveMinimum)}`);
  if (minimum !== undefined) parts.push(`≥ ${fmt(minimum)}`);
  if (exclusiveMaximum !== undefined) parts.push(`< ${fmt(exclusiveMaximum)}`);
  if (maximum !== undefined) parts.push(`≤ ${fmt(maximum)}`);
  return parts.join(", ");
}

/**
 * Why a number typed into a form is refused, or null when the backend would accept it.
 * `text` is the raw input (empty: absent, refused unless the field may be null/omitted).
 */
export function numberProblem(schema: FieldSchema, text: string, required: boolean): string | null {
  const trimmed = text.trim();
  if (trimmed === "") return required ? "required" : null;
  const value = Number(trimmed);
  if (!Number.isFinite(value)) return "not a number";
  if (schema.type === "integer" && !Number.isInteger(value)) return "must be a whole number";
  const { minimum, maximum, exclusiveMinimum, exclusiveMaximum } = schema;
  if (minimum !== undefined && value < minimum) return `must be at least ${fmt(minimum)}`;
  if (exclusiveMinimum !== undefined && value <= exclusiveMinimum)
    return `must be more than ${fmt(exclusiveMinimum)}`;
  if (maximum !== undefined && value > maximum) return `must be at most ${fmt(maximum)}`;
  if (exclusiveMaximum !== undefined && value >= exclusiveMaximum)
    return `must be less than ${fmt(exclusiveMaximum)}`;
  return null;
}

/** Why a text typed into a form is refused, or null. */
export function textProblem(schema: FieldSchema, text: string, required: boolean): string | null {
  const trimmed = text.trim();
  if (trimmed === "") return required ? "required" : null;
  if (schema.minLength !== undefined && trimmed.length < schema.minLength)
    return `at least ${schema.minLength} characters`;
  if (schema.maxLength !== undefined && trimmed.length > schema.maxLength)
    return `at most ${schema.maxLength} characters`;
  // "u": the schema's patterns name code points (a lone surrogate, not half of an emoji).
  if (schema.pattern !== undefined && !new RegExp(schema.pattern, "u").test(trimmed)) {
    // eslint-disable-next-line no-control-regex -- control characters are what it looks for
    if (/[\u0000-\u001f\u007f-\u009f]/u.test(trimmed)) {
      return "must not contain control characters (tab or line breaks only where a field allows them)";
    }
    return "use letters, digits, '.', '_' or '-' (starting with a letter or digit)";
  }
  return null;
}

/** The default of a field as the schema states it. */
export function defaultOf<T>(model: ModelName, name: string): T {
  return field(model, name).default as T;
}
