/**
 * The patient's hip and knee flexion now, on the live page: derived from the newest pedal
 * position in the telemetry and the session's leg model (lib/leg.ts, the same computation as
 * the controller's supervisor), against the session's range-of-motion limits. The record keeps
 * both inputs (every tick's pedal position, the leg with the plan), so the report derives the
 * same angles over the whole session.
 */
import type { Session } from "../api/types";
import { fromStored, jointAngles } from "../lib/leg";
import { num } from "../lib/format";
import type { YZ } from "../lib/path";

export interface JointAnglesProps {
  leg: Session["leg"] | null;
  pedal: YZ | null;
}

export function JointAngles(props: JointAnglesProps) {
  const { leg, pedal } = props;
  if (!leg) {
    return (
      <div class="readout" data-testid="joint-angles">
        <span class="label">Hip / knee</span>
        <span class="value small">no leg model</span>
      </div>
    );
  }
  const { leg: model, rom } = fromStored(leg);
  const angles = pedal ? jointAngles(pedal, model) : null;
  const hipOk = !angles || (angles.hip <= rom.hip_flexion_deg && angles.hip >= -rom.hip_extension_deg);
  const kneeOk = !angles || (angles.knee <= rom.knee_flexion_deg && angles.knee >= rom.knee_extension_deg);
  return (
    <>
      <div class={`readout ${angles ? (hipOk ? "ok" : "off") : ""}`} data-testid="hip-angle">
        <span class="label">Hip flexion</span>
        <span class="value"><span data-testid="hip-value">{num(angles?.hip ?? null, 0, "°")}</span> <small>range {num(-rom.hip_extension_deg, 0)}…{num(rom.hip_flexion_deg, 0)}°</small></span>
      </div>
      <div class={`readout ${angles ? (kneeOk ? "ok" : "off") : ""}`} data-testid="knee-angle">
        <span class="label">Knee flexion</span>
        <span class="value"><span data-testid="knee-value">{num(angles?.knee ?? null, 0, "°")}</span> <small>range {num(rom.knee_extension_deg, 0)}…{num(rom.knee_flexion_deg, 0)}°</small></span>
      </div>
    </>
  );
}
