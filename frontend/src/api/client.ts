/**
 * The one typed fetch helper of the UI.
 *
 * Every request goes through `request()`: it fills the path parameters, encodes the query, sends
 * the session cookie (same origin) and, on state-changing methods, echoes the `helrr_csrf`
 * cookie in `X-CSRF-Token`. Every error comes back as an `ApiError` whose `message` is the
 * backend's `detail` (one line naming the field or the reason), so every page shows API errors
 * the same way (components/ErrorNotice). A 401 also tells the session layer (onUnauthorized).
 */
import type { components, paths } from "./schema";

export type Schemas = components["schemas"];

type Method = "get" | "post" | "put" | "patch" | "delete";

/** Paths of the schema that have an operation for `M`. */
export type PathsFor<M extends Method> = {
  [P in keyof paths]: paths[P][M] extends { responses: unknown } ? P : never;
}[keyof paths];

type Op<P extends keyof paths, M extends Method> = paths[P][M];

type JsonOf<R> = R extends { content: { "application/json": infer J } } ? J : void;

/** The body of the operation's success response (200, 201 or 204). */
export type Ok<O> = O extends { responses: infer R }
  ? R extends { 200: infer A }
    ? JsonOf<A>
    : R extends { 201: infer B }
      ? JsonOf<B>
      : void
  : never;

type BodyOf<O> = O extends { requestBody?: infer B }
  ? NonNullable<B> extends { content: { "application/json": infer J } }
    ? J
    : never
  : never;

type ParamsOf<O, K extends "path" | "query"> = O extends { parameters: infer P }
  ? P extends Record<K, infer Q>
    ? Q
    : P extends Partial<Record<K, infer Q>>
      ? Q
      : never
  : never;

export interface RequestOptions<O> {
  path?: ParamsOf<O, "path">;
  query?: ParamsOf<O, "query">;
  body?: BodyOf<O>;
  signal?: AbortSignal;
}

/** One field error of a 422 answer. */
export interface FieldError {
  loc: (string | number)[];
  msg: string;
}

/** An API error: `message` is the backend's `detail`, `status` the HTTP status (0: no answer). */
export class ApiError extends Error {
  readonly status: number;
  readonly fields: FieldError[];
  readonly errorId: string | null;

  constructor(status: number, detail: string, fields: FieldError[] = [], errorId: string | null = null) {
    super(detail);
    this.name = "ApiError";
    this.status = status;
    this.fields = fields;
    this.errorId = errorId;
  }

  /** The field errors keyed by dotted field name without the "body" prefix. */
  fieldMessages(): Record<string, string> {
    const out: Record<string, string> = {};
    for (const error of this.fields) {
      const parts = error.loc.map(String);
      if (parts.length > 1 && ["body", "query", "path"].includes(parts[0] ?? "")) parts.shift();
      const key = parts.join(".");
      if (!(key in out)) out[key] = error.msg;
    }
    return out;
  }
}

export const CSRF_COOKIE = "helrr_csrf";
export const CSRF_HEADER = "X-CSRF-Token";

/** The value of a cookie readable by the page (the CSRF token), or "". */
export function readCookie(name: string): string {
  for (const part of document.cookie.split(";")) {
    const [key, ...rest] = part.trim().split("=");
    if (key === name) return decodeURIComponent(rest.join("="));
  }
  return "";
}

let unauthorizedHandler: ((error: ApiError) => void) | null = null;

/** Called on every 401 (the session ended or expired) except the login request's own. */
export function onUnauthorized(handler: ((error: ApiError) => void) | null): void {
  unauthorizedHandler = handler;
}

function fillPath(template: string, params: Record<string, unknown> | undefined): string {
  return template.replace(/\{([^}]+)\}/g, (_match, name: string) => {
    const value = params?.[name];
    if (value === undefined || value === null) throw new Error(`path parameter ${name} missing`);
    return encodeURIComponent(String(value));
  });
}

function encodeQuery(query: Record<string, unknown> | undefined): string {
  if (!query) return "";
  const search = new URLSearchParams();
  for (const [key, value] of Object.entries(query)) {
    if (value === undefined || value === null || value === "") continue;
    if (Array.isArray(value)) for (const item of value) search.append(key, String(item));
    else search.append(key, String(value));
  }
  const text = search.toString();
  return text ? `?${text}` : "";
}

/** The URL of an API path with its parameters filled (for downloads and links). */
export function apiUrl<P extends keyof paths>(
  template: P,
  params?: { path?: Record<string, unknown>; query?: Record<string, unknown> },
): string {
  return fillPath(String(template), params?.path) + encodeQuery(params?.query);
}

async function errorFrom(response: Response): Promise<ApiError> {
  let detail = `${response.status} ${response.statusText || "error"}`;
  let fields: FieldError[] = [];
  let errorId: string | null = null;
  try {
    const body: unknown = await response.json();
    if (body && typeof body === "object") {
      const record = body as Record<string, unknown>;
      if (typeof record.detail === "string") detail = record.detail;
      if (Array.isArray(record.errors)) fields = record.errors as FieldError[];
      if (typeof record.error_id === "string") errorId = record.error_id;
    }
  } catch {
    // Not JSON (a proxy's error page): the status line is all there is to say.
  }
  if (response.status === 500 && errorId) detail = `${detail} (error id ${errorId})`;
  return new ApiError(response.status, detail, fields, errorId);
}

/** Send one API request; resolves with the parsed success body, rejects with an ApiError. */
export async function request<M extends Method, P extends PathsFor<M>>(
  method: M,
  path: P,
  options: RequestOptions<Op<P, M>> = {},
): Promise<Ok<Op<P, M>>> {
  const url =
    fillPath(String(path), options.path as Record<string, unknown> | undefined) +
    encodeQuery(options.query as Record<string, unknown> | undefined);
  const headers: Record<string, string> = { Accept: "application/json" };
  if (method !== "get") headers[CSRF_HEADER] = readCookie(CSRF_COOKIE);
  let body: string | undefined;
  if (options.body !== undefined) {
    headers["Content-Type"] = "application/json";
    body = JSON.stringify(options.body);
  }
  let response: Response;
  try {
    response = await fetch(url, {
      method: method.toUpperCase(),
      headers,
      body,
      credentials: "same-origin",
      signal: options.signal,
    });
  } catch (exc) {
    if (exc instanceof DOMException && exc.name === "AbortError") throw exc;
    throw new ApiError(0, "the server cannot be reached: check the network connection");
  }
  if (!response.ok) {
    const error = await errorFrom(response);
    if (response.status === 401 && path !== "/api/v1/auth/login") unauthorizedHandler?.(error);
    throw error;
  }
  if (response.status === 204) return undefined as Ok<Op<P, M>>;
  const type = response.headers.get("content-type") ?? "";
  if (!type.includes("json")) return undefined as Ok<Op<P, M>>;
  return (await response.json()) as Ok<Op<P, M>>;
}

export const api = {
  get: <P extends PathsFor<"get">>(path: P, options?: RequestOptions<Op<P, "get">>) =>
    request("get", path, options),
  post: <P extends PathsFor<"post">>(path: P, options?: RequestOptions<Op<P, "post">>) =>
    request("post", path, options),
  put: <P extends PathsFor<"put">>(path: P, options?: RequestOptions<Op<P, "put">>) =>
    request("put", path, options),
  patch: <P extends PathsFor<"patch">>(path: P, options?: RequestOptions<Op<P, "patch">>) =>
    request("patch", path, options),
  delete: <P extends PathsFor<"delete">>(path: P, options?: RequestOptions<Op<P, "delete">>) =>
    request("delete", path, options),
};

/** Any thrown value as an ApiError (a programming error keeps its message). */
export function asApiError(error: unknown): ApiError {
  if (error instanceof ApiError) return error;
  if (error instanceof Error) return new ApiError(0, error.message);
  return new ApiError(0, String(error));
}
