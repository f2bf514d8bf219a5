/** One request-model property as the OpenAPI schema states it (see scripts/gen-api.mjs). */
export interface FieldSchema {
  readonly nullable: boolean;
  readonly type?: string;
  readonly ref?: string;
  readonly minimum?: number;
  readonly maximum?: number;
  readonly exclusiveMinimum?: number;
  readonly exclusiveMaximum?: number;
  readonly minLength?: number;
  readonly maxLength?: number;
  readonly pattern?: string;
  readonly enum?: readonly (string | number)[];
  readonly default?: unknown;
  readonly description?: string;
  readonly title?: string;
  readonly items?: readonly string[];
}
