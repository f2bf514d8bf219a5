/**
 * The patient's leg on the plan page: a to-scale sagittal drawing (seen from +X, Y right, Z up)
 * of the path and the leg — hip, thigh, knee, calf, ankle, foot on the pedal — drawn at the
 * path's extremes (most and least hip and knee flexion), with a table of those angles against
 * the range-of-motion limits. Angles as controller/leg.py computes them (lib/leg.ts).
 */
import { useEffect, useRef } from "preact/hooks";
import type { TrajectorySpec } from "../api/types";
import { legPoints, pathExtremes, type Extreme, type Leg, type Rom } from "../lib/leg";
import { num } from "../lib/format";
import { samplePath, type YZ } from "../lib/path";

export interface LegViewProps {
  trajectory: TrajectorySpec;
  leg: Leg;
  rom: Rom;
  height?: number;
}

const COLORS = ["#7c3aed", "#0891b2", "#16a34a", "#ea580c"];
const LABELS: Record<Extreme["what"], string> = {
  "hip flexion": "most hip flexion",
  "hip extension": "least hip flexion",
  "knee flexion": "most knee flexion",
  "knee extension": "least knee flexion",
};

export function LegView(props: LegViewProps) {
  const canvas = useRef<HTMLCanvasElement>(null);
  const [ys, zs] = samplePath(props.trajectory, 360);
  const extremes = pathExtremes(ys, zs, props.leg, props.rom);

  useEffect(() => {
    const element = canvas.current;
    if (!element) return;
    const draw = () => {
      const cssWidth = Math.max(200, element.clientWidth);
      const cssHeight = props.height ?? 300;
      const dpr = window.devicePixelRatio || 1;
      element.width = Math.round(cssWidth * dpr);
      element.height = Math.round(cssHeight * dpr);
      const ctx = element.getContext("2d");
      if (!ctx) return;
      ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
      ctx.clearRect(0, 0, cssWidth, cssHeight);
      const poses = extremes.map((e) => legPoints(e.pedal, props.leg));
      const allY = [...Array.from(ys), props.leg.hip_mm[0], ...poses.map((p) => p.knee[0])];
      const allZ = [...Array.from(zs), props.leg.hip_mm[1], ...poses.map((p) => p.knee[1])];
      const minY = Math.min(...allY) - 80;
      const maxY = Math.max(...allY) + 80;
      const minZ = Math.min(...allZ) - 80;
      const maxZ = Math.max(...allZ) + 60;
      const margin = 20;
      const scale = Math.min((cssWidth - 2 * margin) / (maxY - minY), (cssHeight - 2 * margin) / (maxZ - minZ));
      const px = (y: number) => margin + (y - minY) * scale;
      const py = (z: number) => margin + (maxZ - z) * scale;

      // Seat outline under the hip, for orientation.
      ctx.fillStyle = "#e5e7eb";
      const [hy, hz] = props.leg.hip_mm;
      ctx.fillRect(px(hy - 250), py(hz - 70), 300 * scale, 30 * scale);
      ctx.fillRect(px(hy - 250), py(hz + 450), 30 * scale, 480 * scale);

      // The path.
      ctx.strokeStyle = "#2563eb";
      ctx.lineWidth = 3;
      ctx.beginPath();
      for (let i = 0; i < ys.length; i++) {
        const [y, z] = [ys[i] as number, zs[i] as number];
        if (i === 0) ctx.moveTo(px(y), py(z));
        else ctx.lineTo(px(y), py(z));
      }
      if (props.trajectory.kind === "circle") ctx.closePath();
      ctx.stroke();

      // The leg at each extreme: hip → knee → ankle → pedal (the foot).
      ctx.lineCap = "round";
      poses.forEach((pose, i) => {
        const extreme = extremes[i] as Extreme;
        const color = extreme.within ? (COLORS[i] as string) : "#dc2626";
        ctx.strokeStyle = color;
        ctx.lineWidth = extreme.within ? 4 : 6;
        ctx.beginPath();
        const path: YZ[] = [pose.hip, pose.knee, pose.ankle, extreme.pedal];
        path.forEach(([y, z], j) => (j === 0 ? ctx.moveTo(px(y), py(z)) : ctx.lineTo(px(y), py(z))));
        ctx.stroke();
        ctx.fillStyle = color;
        ctx.beginPath();
        ctx.arc(px(pose.knee[0]), py(pose.knee[1]), 5, 0, 2 * Math.PI);
        ctx.fill();
      });
      ctx.fillStyle = "#111827";
      ctx.beginPath();
      ctx.arc(px(hy), py(hz), 7, 0, 2 * Math.PI);
      ctx.fill();
      ctx.font = "12px system-ui, sans-serif";
      ctx.fillText("hip", px(hy) + 9, py(hz) - 6);
    };
    draw();
    const observer = new ResizeObserver(draw);
    observer.observe(element);
    return () => observer.disconnect();
  }, [JSON.stringify(props.trajectory), JSON.stringify(props.leg), JSON.stringify(props.rom), props.height]);

  const allWithin = extremes.every((e) => e.within);
  return (
    <div class="leg-view" data-testid="leg-view" data-within={allWithin ? "yes" : "no"}>
      <canvas ref={canvas} class="sagittal" style={{ height: `${props.height ?? 300}px` }} role="img"
        aria-label="The patient's leg drawn at the path's extremes" />
      <table class="compact" data-testid="leg-extremes">
        <thead><tr><th>At the path's</th><th>Angle</th><th>Limit</th><th /></tr></thead>
        <tbody>
          {extremes.map((e, i) => (
            <tr class={e.within ? "" : "out-of-range"} data-testid={`extreme-${e.what.replace(" ", "-")}`}>
              <td><span style={{ color: e.within ? COLORS[i] : "#dc2626" }}>■</span> {LABELS[e.what]}</td>
              <td>{num(e.angle, 1)}°</td>
              <td>{num(e.limit, 0)}°</td>
              <td>{e.within ? "within" : <strong>beyond the limit</strong>}</td>
            </tr>
          ))}
        </tbody>
      </table>
      {allWithin ? null : (
        <p class="field-error" role="alert" data-testid="leg-warning">The path takes the patient's {extremes.filter((e) => !e.within).map((e) => e.what).join(" and ")} beyond
          the limit: the plan will be refused. Change the path, the hip's position or the limits.</p>
      )}
    </div>
  );
}
