import { describe, expect, it } from "vitest";
import { LiveBuffer } from "./live";

function message(t0: number, n: number, dt = 0.018) {
  const t = Array.from({ length: n }, (_, i) => t0 + i * dt);
  return {
    t_s: t,
    pedal_x_mm: t.map(() => 0),
    pedal_y_mm: t.map((ti) => -670 + 100 * ti),
    pedal_z_mm: t.map(() => 570),
    mcf_raw_n: t.map(() => 20),
    mcf_filtered_n: t.map(() => 19),
    v_t_mm_s: t.map(() => -75),
    v_n_mm_s: t.map(() => 1),
    error_mm: t.map(() => 0.5),
    cycles: t.map(() => 0),
    phase: t.map(() => 1),
  };
}

describe("LiveBuffer", () => {
  it("derives the actual speed from positions and |V_t| as the desired speed", () => {
    const buffer = new LiveBuffer(30);
    expect(buffer.add(message(0, 6))).toBe(6);
    expect(buffer.columns.speed_mm_s[0]).toBeNull();
    expect(buffer.columns.speed_mm_s[5]).toBeCloseTo(100, 9);
    expect(buffer.columns.desired_speed_mm_s[3]).toBe(75);
  });
  it("skips replayed samples and keeps only the window", () => {
    const buffer = new LiveBuffer(5);
    buffer.add(message(0, 100, 0.1));
    expect(buffer.add(message(2, 10, 0.1))).toBe(0);
    buffer.add(message(10, 100, 0.1));
    const t = buffer.columns.t_s as number[];
    expect(t[t.length - 1]).toBeCloseTo(19.9, 9);
    expect((t[0] as number) >= 19.9 - 5 - 1.5).toBe(true);
    expect(buffer.total).toBe(200);
    for (const name of Object.keys(buffer.columns) as (keyof typeof buffer.columns)[]) {
      expect(buffer.columns[name]).toHaveLength(buffer.length);
    }
  });
});
