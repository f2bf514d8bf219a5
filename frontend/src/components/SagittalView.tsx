/**
 * A to-scale drawing of the sagittal plane (x = 0) of {O-XYZ}, seen from +X: Y to the right,
 * Z up, equal millimetres per pixel on both axes. Shows the robot's leg linkage from O (the
 * universal joint) through the knee to the pedal, the reference path with its direction, a
 * 100 mm grid and scale bar, optionally the actual pedal path (report) and the approach: the
 * straight way from where the pedal stands (the robot's latest status) to the path's start.
 */
import { useEffect, useRef } from "preact/hooks";
import type { TrajectorySpec } from "../api/types";
import { kneeYZ, lineDirection, pathStart, samplePath, type YZ } from "../lib/path";

export interface SagittalViewProps {
  trajectory: TrajectorySpec;
  direction?: "ccw" | "cw" | null;
  thighMm: number;
  calfMm: number;
  /** Where to draw the leg (default: the path's start, the top of the circle or P₀). */
  pedal?: YZ | null;
  /** Where the pedal stands now: the leg is drawn there, with the approach to the start. */
  approachFrom?: YZ | null;
  actual?: [ArrayLike<number>, ArrayLike<number>] | null;
  height?: number;
  label: string;
}

const GRID_MM = 100;

function startPoint(t: TrajectorySpec): YZ {
  const [, y, z] = pathStart(t);
  return [y, z];
}

export function SagittalView(props: SagittalViewProps) {
  const canvas = useRef<HTMLCanvasElement>(null);

  useEffect(() => {
    const element = canvas.current;
    if (!element) return;
    const draw = () => {
      const cssWidth = Math.max(200, element.clientWidth);
      const cssHeight = props.height ?? 320;
      const dpr = window.devicePixelRatio || 1;
      element.width = Math.round(cssWidth * dpr);
      element.height = Math.round(cssHeight * dpr);
      const ctx = element.getContext("2d");
      if (!ctx) return;
      ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
      ctx.clearRect(0, 0, cssWidth, cssHeight);

      const [ys, zs] = samplePath(props.trajectory, 180);
      const start = startPoint(props.trajectory);
      const from = props.approachFrom ?? null;
      const pedal = from ?? props.pedal ?? start;
      const knee = kneeYZ(pedal, props.thighMm, props.calfMm);
      const allY = [0, ...ys, pedal[0], ...(knee ? [knee[0]] : [])];
      const allZ = [0, ...zs, pedal[1], ...(knee ? [knee[1]] : [])];
      if (props.actual) {
        const [ay, az] = props.actual;
        for (let i = 0; i < ay.length; i += Math.max(1, Math.floor(ay.length / 400))) {
          const y = ay[i] as number;
          const z = az[i] as number;
          if (Number.isFinite(y) && Number.isFinite(z)) {
            allY.push(y);
            allZ.push(z);
          }
        }
      }
      const minY = Math.min(...allY) - 60;
      const maxY = Math.max(...allY) + 60;
      const minZ = Math.min(...allZ) - 60;
      const maxZ = Math.max(...allZ) + 60;
      const margin = 36;
      const scale = Math.min((cssWidth - 2 * margin) / (maxY - minY), (cssHeight - 2 * margin) / (maxZ - minZ));
      const offsetX = margin + ((cssWidth - 2 * margin) - scale * (maxY - minY)) / 2;
      const offsetY = margin + ((cssHeight - 2 * margin) - scale * (maxZ - minZ)) / 2;
      const px = (y: number) => offsetX + (y - minY) * scale;
      const py = (z: number) => offsetY + (maxZ - z) * scale;

      // Grid every 100 mm, labelled in mm.
      ctx.strokeStyle = "#e5e8ec";
      ctx.fillStyle = "#6b7280";
      ctx.lineWidth = 1;
      ctx.font = "11px system-ui, sans-serif";
      for (let y = Math.ceil(minY / GRID_MM) * GRID_MM; y <= maxY; y += GRID_MM) {
        ctx.beginPath();
        ctx.moveTo(px(y), py(maxZ));
        ctx.lineTo(px(y), py(minZ));
        ctx.stroke();
        ctx.fillText(String(y), px(y) + 2, cssHeight - 4);
      }
      for (let z = Math.ceil(minZ / GRID_MM) * GRID_MM; z <= maxZ; z += GRID_MM) {
        ctx.beginPath();
        ctx.moveTo(px(minY), py(z));
        ctx.lineTo(px(maxY), py(z));
        ctx.stroke();
        ctx.fillText(String(z), 2, py(z) - 2);
      }
      ctx.fillStyle = "#374151";
      ctx.fillText("Y (mm) →", cssWidth - 70, cssHeight - 16);
      ctx.fillText("↑ Z (mm)", 4, 12);

      // Scale bar: 100 mm.
      const barX = cssWidth - margin - 100 * scale;
      const barY = margin - 14;
      ctx.strokeStyle = "#111827";
      ctx.lineWidth = 3;
      ctx.beginPath();
      ctx.moveTo(barX, barY);
      ctx.lineTo(barX + 100 * scale, barY);
      ctx.stroke();
      ctx.fillStyle = "#111827";
      ctx.fillText("100 mm", barX, barY - 4);

      // Reference path.
      ctx.strokeStyle = "#2563eb";
      ctx.lineWidth = 3;
      ctx.setLineDash(props.actual ? [8, 5] : []);
      ctx.beginPath();
      ys.forEach((y, i) => {
        const z = zs[i] as number;
        if (i === 0) ctx.moveTo(px(y), py(z));
        else ctx.lineTo(px(y), py(z));
      });
      ctx.stroke();
      ctx.setLineDash([]);
      drawDirection(ctx, props, px, py);

      // Actual path.
      if (props.actual) {
        const [ay, az] = props.actual;
        ctx.strokeStyle = "#dc2626";
        ctx.lineWidth = 1.5;
        ctx.beginPath();
        let started = false;
        for (let i = 0; i < ay.length; i++) {
          const y = ay[i] as number;
          const z = az[i] as number;
          if (!Number.isFinite(y) || !Number.isFinite(z)) {
            started = false;
            continue;
          }
          if (!started) ctx.moveTo(px(y), py(z));
          else ctx.lineTo(px(y), py(z));
          started = true;
        }
        ctx.stroke();
      }

      // The approach: straight from the pedal to the path's start, before the program.
      if (from && Math.hypot(start[0] - from[0], start[1] - from[1]) > 1) {
        ctx.strokeStyle = "#d97706";
        ctx.fillStyle = "#d97706";
        ctx.lineWidth = 2;
        ctx.setLineDash([6, 4]);
        ctx.beginPath();
        ctx.moveTo(px(from[0]), py(from[1]));
        ctx.lineTo(px(start[0]), py(start[1]));
        ctx.stroke();
        ctx.setLineDash([]);
        const angle = Math.atan2(py(start[1]) - py(from[1]), px(start[0]) - px(from[0]));
        const [ax, ay] = [px(start[0]), py(start[1])];
        ctx.beginPath();
        ctx.moveTo(ax, ay);
        ctx.lineTo(ax - 10 * Math.cos(angle - 0.4), ay - 10 * Math.sin(angle - 0.4));
        ctx.lineTo(ax - 10 * Math.cos(angle + 0.4), ay - 10 * Math.sin(angle + 0.4));
        ctx.closePath();
        ctx.fill();
        ctx.fillText("approach", (px(from[0]) + ax) / 2 + 6, (py(from[1]) + ay) / 2 - 6);
        ctx.fillStyle = "#2563eb";
        ctx.beginPath();
        ctx.arc(ax, ay, 5, 0, 2 * Math.PI);
        ctx.fill();
        ctx.fillText("start", ax + 8, ay + 14);
      }

      // Leg linkage O → knee → pedal.
      ctx.strokeStyle = "#374151";
      ctx.lineWidth = 6;
      ctx.lineCap = "round";
      ctx.beginPath();
      ctx.moveTo(px(0), py(0));
      if (knee) ctx.lineTo(px(knee[0]), py(knee[1]));
      ctx.lineTo(px(pedal[0]), py(pedal[1]));
      ctx.stroke();
      for (const [y, z, r, color] of [
        [0, 0, 7, "#111827"],
        ...(knee ? [[knee[0], knee[1], 6, "#374151"]] : []),
        [pedal[0], pedal[1], 7, "#f59e0b"],
      ] as [number, number, number, string][]) {
        ctx.fillStyle = color;
        ctx.beginPath();
        ctx.arc(px(y), py(z), r, 0, 2 * Math.PI);
        ctx.fill();
      }
      ctx.fillStyle = "#111827";
      ctx.fillText("O", px(0) + 9, py(0) + 4);
      ctx.fillText("pedal", px(pedal[0]) + 9, py(pedal[1]) - 6);
    };
    draw();
    const observer = new ResizeObserver(draw);
    observer.observe(element);
    return () => observer.disconnect();
  }, [props.trajectory, props.direction, props.thighMm, props.calfMm, props.pedal, props.approachFrom?.[0],
    props.approachFrom?.[1], props.actual, props.height]);

  return <canvas ref={canvas} class="sagittal" style={{ height: `${props.height ?? 320}px` }} role="img" aria-label={props.label} />;
}

function drawDirection(
  ctx: CanvasRenderingContext2D,
  props: SagittalViewProps,
  px: (y: number) => number,
  py: (z: number) => number,
): void {
  const t = props.trajectory;
  ctx.strokeStyle = "#2563eb";
  ctx.fillStyle = "#2563eb";
  ctx.lineWidth = 2;
  let from: YZ;
  let to: YZ;
  if (t.kind === "circle") {
    const [, cy, cz] = t.center_mm ?? [0, -670, 470];
    const r = t.radius_mm ?? 100;
    const sign = props.direction === "cw" ? -1 : 1;
    // An arrow along the path at the right-most point (angle 0), pointing the way it turns.
    from = [cy + r, cz - sign * r * 0.25];
    to = [cy + r, cz + sign * r * 0.25];
  } else {
    const [, y0, z0] = t.start_mm ?? [0, -810, 290];
    const [dy, dz] = lineDirection(t.inclination_deg ?? 10);
    const length = t.length_mm ?? 250;
    from = [y0 + dy * length * 0.4 - dz * 25, z0 + dz * length * 0.4 + dy * 25];
    to = [y0 + dy * length * 0.6 - dz * 25, z0 + dz * length * 0.6 + dy * 25];
  }
  const [x1, y1, x2, y2] = [px(from[0]), py(from[1]), px(to[0]), py(to[1])];
  ctx.beginPath();
  ctx.moveTo(x1, y1);
  ctx.lineTo(x2, y2);
  ctx.stroke();
  const angle = Math.atan2(y2 - y1, x2 - x1);
  ctx.beginPath();
  ctx.moveTo(x2, y2);
  ctx.lineTo(x2 - 10 * Math.cos(angle - 0.4), y2 - 10 * Math.sin(angle - 0.4));
  ctx.lineTo(x2 - 10 * Math.cos(angle + 0.4), y2 - 10 * Math.sin(angle + 0.4));
  ctx.closePath();
  ctx.fill();
  ctx.fillText(t.kind === "circle" ? (props.direction === "cw" ? "clockwise" : "counter-clockwise") : "forward (+d)", x2 + 6, y2);
}
