/**
 * The one way the UI shows an API error: a red box with what failed and the backend's reason
 * (its `detail`), announced to screen readers. Pages never format errors themselves.
 */
import type { ApiError } from "../api/client";

export function ErrorNotice({ error, action }: { error: ApiError | null; action?: string }) {
  if (!error) return null;
  const status = error.status ? `HTTP ${error.status}` : "no answer";
  return (
    <div class="error-notice" role="alert" data-status={error.status}>
      <strong>{action ? `Could not ${action}` : "Something went wrong"}:</strong>{" "}
      <span class="error-detail">{error.message}</span> <span class="error-status">({status})</span>
    </div>
  );
}
