/**
 * A robot's state as every page shows it, from the live state (lib/robots.ts): a badge coloured
 * by what the robot can do (red: latched in fault or emergency stop; green: ready or running;
 * amber: getting ready or paused; grey: offline), and, while it is latched, its cause with the
 * Reset action for the roles that may reset.
 */
import { api } from "../api/client";
import { canRunSessions, useAuth } from "../lib/auth";
import type { RobotPresence } from "../lib/live";
import { isLatched, robotStateText } from "../lib/robots";
import { useAction } from "../lib/useApi";
import { ErrorNotice } from "./ErrorNotice";

function tone(robot: RobotPresence | undefined): string {
  if (!robot || !robot.online) return "offline";
  if (isLatched(robot)) return "latched";
  if (robot.state === "ready" || robot.state === "running") return "online";
  return "pending";
}

export function RobotBadge({ robot, testId }: { robot: RobotPresence | undefined; testId?: string }) {
  const t = tone(robot);
  return (
    <span class={`badge robot-${t}`} data-testid={testId} data-state={robot?.online ? robot.state ?? "" : "offline"}>
      {robotStateText(robot)}
    </span>
  );
}

/** Why the robot is latched, in the controller's words. */
export function latchCause(robot: RobotPresence | undefined): string {
  const cause = robot?.cause;
  if (!cause) return robot?.state === "estop" ? "the emergency stop was pressed" : "the cause was not reported";
  // The backend's plain words first (controller/safety_texts.py); the code stays in the record.
  const text = (cause as { text?: { title?: string; happened?: string } }).text;
  // The sentence's own full stop goes: the notice adds its own after the cause.
  if (text?.title) return text.happened ? `${text.title} — ${text.happened.replace(/\.\s*$/, "")}` : text.title;
  return cause.message || cause.kind;
}

/**
 * The latched robot's cause and its Reset (admin, therapist). Reset clears the latch and never
 * moves the robot; the robot gets ready again by itself a moment later.
 */
export function LatchNotice({ robot, compact }: { robot: RobotPresence | undefined; compact?: boolean }) {
  const { user } = useAuth();
  const action = useAction();
  if (!robot || !isLatched(robot)) return null;
  const reset = () =>
    void action.run(() => api.post("/api/v1/robots/{robot_id}/reset", { path: { robot_id: robot.robot_id } }));
  const what = robot.state === "estop" ? "EMERGENCY STOP" : "FAULT";
  return (
    <span class={compact ? "latch compact" : "latch"} role="alert" data-testid={`latch-${robot.name ?? robot.robot_id}`}>
      <span>
        <strong>{compact ? `${robot.name ?? "robot"} ${what}` : `Robot ${robot.name ?? ""} in ${what}`}</strong>
        {compact ? null : <>: {latchCause(robot)}. It stays stopped until it is reset.</>}
      </span>
      {canRunSessions(user) ? (
        <button type="button" onClick={reset} disabled={action.busy} title={latchCause(robot)}>
          {action.busy ? "Resetting…" : compact ? "Reset" : "Reset the robot"}
        </button>
      ) : null}
      <ErrorNotice error={action.error} action="reset the robot" />
    </span>
  );
}
