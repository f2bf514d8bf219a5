/**
 * The emergency stop: one click, no confirmation, accepted for any signed-in role. It stops
 * the robot (POST /robots/{id}/estop, or the session's estop) and latches it until a reset;
 * the pages learn the new state from the live state's push (lib/robots.ts).
 */
import { api } from "../api/client";
import { useAction } from "../lib/useApi";
import { ErrorNotice } from "./ErrorNotice";

export interface EStopProps {
  robotId: number;
  robotName?: string | null;
  sessionId?: number;
  compact?: boolean;
  onDone?: () => void;
}

export function EStopButton(props: EStopProps) {
  const action = useAction();
  const press = () =>
    void action
      .run(async () => {
        if (props.sessionId !== undefined) {
          await api.post("/api/v1/sessions/{session_id}/estop", { path: { session_id: props.sessionId } });
        } else {
          await api.post("/api/v1/robots/{robot_id}/estop", { path: { robot_id: props.robotId } });
        }
        props.onDone?.();
      });
  return (
    <div class={props.compact ? "estop-wrap compact" : "estop-wrap"}>
      <button
        type="button"
        class={props.compact ? "estop compact" : "estop"}
        onClick={press}
        aria-label={`Emergency stop${props.robotName ? ` of robot ${props.robotName}` : ""}`}
        data-testid="estop"
      >
        {action.busy ? "STOPPING…" : props.compact ? `E-STOP ${props.robotName ?? ""}` : "EMERGENCY STOP"}
      </button>
      <ErrorNotice error={action.error} action="send the emergency stop" />
    </div>
  );
}
