import { describe, expect, it } from "vitest";
import { isLatched, isReady, laterStatus, robotStateText } from "./robots";
import { phaseText, startBlocker, targetDurationS } from "./sessions";

describe("laterStatus", () => {
  it("never brings an ended session back, whatever order answers and pushes arrive in", () => {
    // A Start answered "running" after the fault it raced was pushed.
    expect(laterStatus("fault", "running")).toBe("fault");
    expect(laterStatus("aborted", "paused")).toBe("aborted");
    expect(laterStatus("completed", "planned")).toBe("completed");
  });
  it("never goes back to planned, and follows running and paused both ways", () => {
    expect(laterStatus("running", "planned")).toBe("running");
    expect(laterStatus("planned", "running")).toBe("running");
    expect(laterStatus("running", "paused")).toBe("paused");
    expect(laterStatus("paused", "running")).toBe("running");
    expect(laterStatus("running", "fault")).toBe("fault");
    expect(laterStatus(null, "planned")).toBe("planned");
  });
});

describe("robot state", () => {
  const robot = (state: string | null, online = true) => ({ robot_id: 1, name: "sim-1", online, state });
  it("is latched only online in fault or estop", () => {
    expect(isLatched(robot("fault"))).toBe(true);
    expect(isLatched(robot("estop"))).toBe(true);
    expect(isLatched(robot("fault", false))).toBe(false);
    expect(isLatched(robot("ready"))).toBe(false);
  });
  it("is ready when ready or stopped after a session, never while latched or idle", () => {
    expect(isReady(robot("ready"))).toBe(true);
    expect(isReady(robot("stopped"))).toBe(true);
    expect(isReady(robot("idle"))).toBe(false);
    expect(isReady(robot("fault"))).toBe(false);
    expect(isReady(robot("ready", false))).toBe(false);
  });
  it("names a fault plainly, never as 'online · fault'", () => {
    expect(robotStateText(robot("fault"))).toBe("FAULT");
    expect(robotStateText(robot("estop"))).toBe("EMERGENCY STOP");
    expect(robotStateText(robot("ready", false))).toBe("offline");
    expect(startBlocker(robot("fault"))).toMatch(/Reset/);
    expect(startBlocker(robot("idle"))).toMatch(/getting ready/);
    expect(startBlocker(robot("ready"))).toBe("");
  });
});

describe("figure cards", () => {
  it("the phase follows the session's state", () => {
    expect(phaseText("running", "running", "active")).toBe("active (FPVC)");
    expect(phaseText("paused", "paused", "warmup")).toBe("paused (in warm-up (passive))");
    expect(phaseText("completed", "stopped", "active")).toBe("completed");
    expect(phaseText("aborted", "estop", "active")).toBe("aborted");
    expect(phaseText("fault", "fault", "active")).toBe("stopped by a fault");
    expect(phaseText("planned", "ready", null)).toBe("not started");
  });
  it("the target counts the whole program", () => {
    expect(targetDurationS({ duration_target_s: 600, program: { warmup_s: 60, cooldown_s: 30 } })).toBe(690);
    expect(targetDurationS({ duration_target_s: 120, program: {} })).toBe(120);
    expect(targetDurationS({ duration_target_s: null, program: {} })).toBeNull();
  });
});
