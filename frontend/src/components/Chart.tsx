/**
 * uPlot charts: a thin Preact wrapper. Static charts pass `data`; live charts take the uPlot
 * instance through `onReady` and call `setData` themselves once per animation frame, so a chart
 * never re-renders through Preact at the stream's rate.
 *
 * Markers (parameter changes, safety events) are vertical lines drawn in uPlot's `draw` hook at
 * x values read from `markers.current`, so adding one needs no chart rebuild.
 */
import { useEffect, useRef } from "preact/hooks";
import uPlot from "uplot";
import "uplot/dist/uPlot.min.css";

export interface SeriesSpec {
  label: string;
  stroke: string;
  width?: number;
  dash?: number[];
  scale?: string;
  points?: boolean;
}

export interface Marker {
  x: number;
  label: string;
  color: string;
}

export interface ChartProps {
  title: string;
  xLabel: string;
  yLabel: string;
  series: SeriesSpec[];
  data?: uPlot.AlignedData;
  height?: number;
  /** Time axis (s) or a plain numeric x axis. */
  xTime?: boolean;
  markers?: { current: Marker[] };
  onReady?: (chart: uPlot) => void;
  /** A second y axis on the right for series with scale "y2". */
  y2Label?: string;
  yRange?: [number, number];
  /** Extra canvas drawing after the series (e.g. reference lines), in data coordinates. */
  drawExtra?: (chart: uPlot) => void;
  testId?: string;
}

function drawMarkers(chart: uPlot, markers: Marker[]): void {
  const ctx = chart.ctx;
  const { top, height, left, width } = chart.bbox;
  ctx.save();
  ctx.lineWidth = 2 * devicePixelRatio;
  ctx.font = `${11 * devicePixelRatio}px system-ui, sans-serif`;
  ctx.textBaseline = "top";
  for (const marker of markers) {
    const x = chart.valToPos(marker.x, "x", true);
    if (!Number.isFinite(x) || x < left || x > left + width) continue;
    ctx.strokeStyle = marker.color;
    ctx.setLineDash([6 * devicePixelRatio, 4 * devicePixelRatio]);
    ctx.beginPath();
    ctx.moveTo(x, top);
    ctx.lineTo(x, top + height);
    ctx.stroke();
    ctx.fillStyle = marker.color;
    ctx.fillText(marker.label, x + 3 * devicePixelRatio, top + 2 * devicePixelRatio);
  }
  ctx.restore();
}

export function Chart(props: ChartProps) {
  const host = useRef<HTMLDivElement>(null);
  const chart = useRef<uPlot | null>(null);
  const propsRef = useRef(props);
  propsRef.current = props;
  const seriesKey = props.series.map((s) => `${s.label}|${s.stroke}|${s.scale ?? "y"}`).join(",");

  useEffect(() => {
    const element = host.current;
    if (!element) return;
    const p = propsRef.current;
    const hasY2 = p.series.some((s) => s.scale === "y2");
    const options: uPlot.Options = {
      width: Math.max(200, element.clientWidth),
      height: p.height ?? 220,
      title: p.title,
      scales: {
        x: p.xTime
          ? {
              time: true,
              // One session alone would get uPlot's default span of years (its single-point
              // widening adds 86400 / ms, i.e. 1000 days with times in seconds): a day around it.
              range: (u: uPlot, min: number, max: number): uPlot.Range.MinMax => {
                const only = u.data[0].length === 1 ? u.data[0][0] : undefined;
                if (only !== undefined) return [only - 43_200, only + 43_200];
                const pad = max > min ? (max - min) * 0.04 : 43_200;
                return [min - pad, max + pad];
              },
            }
          : { time: false },
        y: p.yRange ? { range: p.yRange } : { auto: true },
        ...(hasY2 ? { y2: { auto: true } } : {}),
      },
      axes: [
        { label: p.xLabel, stroke: "#334", grid: { stroke: "#e3e6ea" } },
        { label: p.yLabel, stroke: "#334", grid: { stroke: "#e3e6ea" }, size: 60 },
        ...(hasY2 ? [{ label: p.y2Label ?? "", scale: "y2", side: 1, stroke: "#334", grid: { show: false }, size: 60 }] : []),
      ],
      series: [
        { label: p.xLabel },
        ...p.series.map((s) => ({
          label: s.label,
          stroke: s.stroke,
          width: s.width ?? 2,
          scale: s.scale ?? "y",
          ...(s.dash ? { dash: s.dash } : {}),
          points: { show: s.points ?? false, size: 4, stroke: s.stroke, fill: s.stroke },
          spanGaps: false,
        })),
      ],
      legend: { show: true, live: false },
      cursor: { drag: { x: true, y: false } },
      hooks: {
        draw: [
          (u: uPlot) => {
            const current = propsRef.current;
            if (current.markers) drawMarkers(u, current.markers.current);
            current.drawExtra?.(u);
          },
        ],
      },
    };
    const empty: uPlot.AlignedData = [[], ...p.series.map(() => [])];
    const instance = new uPlot(options, p.data ?? empty, element);
    chart.current = instance;
    p.onReady?.(instance);
    const observer = new ResizeObserver(() => {
      const width = Math.max(200, element.clientWidth);
      if (Math.abs(width - instance.width) > 1) instance.setSize({ width, height: instance.height });
    });
    observer.observe(element);
    return () => {
      observer.disconnect();
      instance.destroy();
      chart.current = null;
    };
  }, [seriesKey, props.height]);

  useEffect(() => {
    if (chart.current && props.data) chart.current.setData(props.data);
  }, [props.data]);

  return (
    <figure class="chart" data-testid={props.testId}>
      <div ref={host} class="chart-host" role="img" aria-label={`${props.title}: ${props.yLabel} against ${props.xLabel}`} />
    </figure>
  );
}
