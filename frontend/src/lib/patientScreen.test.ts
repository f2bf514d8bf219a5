import { describe, expect, it } from "vitest";
import { linearThresholdN } from "./fpvc";
import { BAR, bandsOf, cadenceRpm, cadenceVerdict, effortZone, scalePosition } from "./patientScreen";

const P = { f_i_n: 10, k_l_mm_per_n_s: 7.5, v_lm_mm_s: 70, v_max_mm_s: 150 };

describe("effort bands (Eq. 20)", () => {
  const bands = bandsOf(P, 80);
  it("put the green band exactly on the linear segment F_i..F_b", () => {
    expect(bands.startN).toBe(10);
    expect(bands.greenEndN).toBeCloseTo(linearThresholdN(P), 12);
    expect(effortZone(10, bands)).toBe("rest");
    expect(effortZone(10.01, bands)).toBe("green");
    expect(effortZone(-(10 + 70 / 7.5), bands)).toBe("green");
    expect(effortZone(20, bands)).toBe("strong");
    expect(effortZone(80, bands)).toBe("spasm");
    expect(effortZone(null, bands)).toBeNull();
    expect(effortZone(Number.NaN, bands)).toBeNull();
  });
  it("map the bands onto fixed parts of the bar, continuously and clamped", () => {
    expect(bands.topN).toBeCloseTo(92, 12);
    expect(scalePosition(0, bands)).toBe(0);
    expect(scalePosition(5, bands)).toBeCloseTo(0.1, 12);
    expect(scalePosition(10, bands)).toBeCloseTo(BAR.start, 12);
    expect(scalePosition(-bands.greenEndN, bands)).toBeCloseTo(BAR.greenEnd, 12);
    expect(scalePosition(80, bands)).toBeCloseTo(BAR.spasm, 12);
    expect(scalePosition(1000, bands)).toBe(1);
    for (let f = 0; f < 100; f += 0.5) expect(scalePosition(f + 0.5, bands)).toBeGreaterThanOrEqual(scalePosition(f, bands));
  });
  it("ignore a spasm threshold below the green band", () => {
    const b = bandsOf(P, 5);
    expect(b.spasmN).toBeNull();
    expect(b.topN).toBeCloseTo(2 * linearThresholdN(P), 12);
  });
});

describe("cadence", () => {
  it("counts cycles per minute over the newest window", () => {
    const times = Array.from({ length: 61 }, (_, i) => i);
    const cycles = times.map((t) => Math.floor(t / 7.5));
    expect(cadenceRpm(times, cycles, 20)).toBeCloseTo(((8 - 5) * 60) / 20, 12);
  });
  it("uses the whole session while it is younger than the window", () => {
    expect(cadenceRpm([0, 2, 4, 6], [0, 0, 1, 1], 20)).toBeCloseTo(10, 12);
    expect(cadenceRpm([0], [0])).toBeNull();
  });
  it("judges ±15 % of the target as on target", () => {
    expect(cadenceVerdict(8, 8)).toBe("ok");
    expect(cadenceVerdict(6.7, 8)).toBe("slow");
    expect(cadenceVerdict(9.3, 8)).toBe("fast");
    expect(cadenceVerdict(null, 8)).toBeNull();
  });
});
