/**
 * The report's gait curves: the patient's hip and knee flexion over the cycle (binned by the
 * place along the path, mean and range per 2 % of the cycle), with the session's
 * range-of-motion limits drawn across. Derived from the stored pedal positions and the leg
 * model stored with the plan (lib/leg.ts, the controller's computation).
 */
import type uPlot from "uplot";
import { api } from "../api/client";
import type { Session } from "../api/types";
import { fromStored, gaitCurves } from "../lib/leg";
import { num } from "../lib/format";
import { useApi } from "../lib/useApi";
import { Chart } from "./Chart";
import { ErrorNotice } from "./ErrorNotice";

const COLUMNS = ["path_phase", "pedal_y_mm", "pedal_z_mm", "phase"];

export function JointCurves(props: { session: Session }) {
  const { session } = props;
  const stored = session.leg ?? null;
  const telemetry = useApi(
    (signal) => stored && session.n_samples > 0
      ? api.get("/api/v1/sessions/{session_id}/telemetry", { path: { session_id: session.id }, query: { columns: COLUMNS }, signal })
      : Promise.resolve(null),
    [session.id, session.n_samples, stored !== null],
  );
  if (!stored) return <p class="muted" data-testid="joint-curves">No leg model with this session: hip and knee angles were not estimated.</p>;
  if (telemetry.error) return <ErrorNotice error={telemetry.error} action="load the joint angles" />;
  const columns = telemetry.data?.columns as Record<string, (number | null)[]> | undefined;
  if (!columns) return null;
  const { leg, rom } = fromStored(stored);
  const curves = gaitCurves(columns, leg);
  const band = (curve: typeof curves.hip, low: number, high: number) =>
    [curve.phasePct, curve.mean, curve.min, curve.max, curve.phasePct.map(() => high), curve.phasePct.map(() => low)] as uPlot.AlignedData;
  const reached = (values: (number | null)[], pick: (a: number, b: number) => number) =>
    values.reduce<number | null>((acc, v) => (v === null ? acc : acc === null ? v : pick(acc, v)), null);
  return (
    <div data-testid="joint-curves">
      <Chart title="Hip flexion over the cycle" xLabel="cycle (%)" yLabel="°" xTime={false} height={220} testId="report-hip"
        data={band(curves.hip, -rom.hip_extension_deg, rom.hip_flexion_deg)}
        series={[{ label: "mean (°)", stroke: "#7c3aed", width: 3 }, { label: "least (°)", stroke: "#c4b5fd", width: 1 },
          { label: "most (°)", stroke: "#c4b5fd", width: 1 }, { label: `flexion limit ${num(rom.hip_flexion_deg, 0)}°`, stroke: "#dc2626", dash: [6, 4] },
          { label: `extension limit ${num(-rom.hip_extension_deg, 0)}°`, stroke: "#dc2626", dash: [2, 4] }]} />
      <Chart title="Knee flexion over the cycle" xLabel="cycle (%)" yLabel="°" xTime={false} height={220} testId="report-knee"
        data={band(curves.knee, rom.knee_extension_deg, rom.knee_flexion_deg)}
        series={[{ label: "mean (°)", stroke: "#0891b2", width: 3 }, { label: "least (°)", stroke: "#a5f3fc", width: 1 },
          { label: "most (°)", stroke: "#a5f3fc", width: 1 }, { label: `flexion limit ${num(rom.knee_flexion_deg, 0)}°`, stroke: "#dc2626", dash: [6, 4] },
          { label: `extension limit ${num(rom.knee_extension_deg, 0)}°`, stroke: "#dc2626", dash: [2, 4] }]} />
      <p class="muted" data-testid="rom-reached">Range reached: hip {num(reached(curves.hip.min, Math.min), 0)}…{num(reached(curves.hip.max, Math.max), 0)}°,
        knee {num(reached(curves.knee.min, Math.min), 0)}…{num(reached(curves.knee.max, Math.max), 0)}° (limits hip {num(-rom.hip_extension_deg, 0)}…{num(rom.hip_flexion_deg, 0)}°,
        knee {num(rom.knee_extension_deg, 0)}…{num(rom.knee_flexion_deg, 0)}°); leg model with the hip {stored.hip_source === "seat" ? "from the seat's default" : "as measured"}.</p>
    </div>
  );
}
