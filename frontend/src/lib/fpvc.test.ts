import { describe, expect, it } from "vitest";
import { forceForSpeedN, linearThresholdN, sampleMap, tangentialSpeedMmS } from "./fpvc";

const P = { f_i_n: 10, k_l_mm_per_n_s: 7.5, v_lm_mm_s: 70, v_max_mm_s: 150 };

describe("Eq. 20 map", () => {
  it("is zero up to F_i, for either sign", () => {
    expect(tangentialSpeedMmS(0, P)).toBe(0);
    expect(tangentialSpeedMmS(10, P)).toBe(0);
    expect(tangentialSpeedMmS(-9.99, P)).toBe(0);
  });
  it("is linear up to F_b and continuous there", () => {
    const fb = linearThresholdN(P);
    expect(fb).toBeCloseTo(10 + 70 / 7.5, 12);
    expect(tangentialSpeedMmS(12, P)).toBeCloseTo(15, 12);
    expect(tangentialSpeedMmS(-12, P)).toBeCloseTo(15, 12);
    expect(tangentialSpeedMmS(fb - 1e-9, P)).toBeCloseTo(70, 6);
    expect(tangentialSpeedMmS(fb + 1e-9, P)).toBeCloseTo(70, 6);
  });
  it("follows the parabola beyond F_b and the cap", () => {
    expect(tangentialSpeedMmS(30, P)).toBeCloseTo(Math.sqrt(7.5 * 70 * 20), 9);
    expect(tangentialSpeedMmS(1000, P)).toBe(150);
  });
  it("samples and inverts consistently", () => {
    const [f, v] = sampleMap(P, 60, 61);
    expect(f).toHaveLength(61);
    expect(v[0]).toBe(0);
    for (const speed of [5, 70, 100]) {
      const force = forceForSpeedN(speed, P);
      expect(force).not.toBeNull();
      expect(tangentialSpeedMmS(force as number, P)).toBeCloseTo(speed, 9);
    }
    expect(forceForSpeedN(151, P)).toBeNull();
  });
  it("gives NaN for a non-finite force", () => {
    expect(Number.isNaN(tangentialSpeedMmS(Number.NaN, P))).toBe(true);
  });
});
