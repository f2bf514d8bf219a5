import { describe, expect, it } from "vitest";
import { approachOf, cycleLengthMm, kneeYZ, pathStart, samplePath, signedErrorMm, speedForCadenceMmS } from "./path";

const circle = { kind: "circle" as const, center_mm: [0, -670, 470] as [number, number, number], radius_mm: 100 };
const line = {
  kind: "line" as const, start_mm: [0, -810, 290] as [number, number, number], inclination_deg: 10, length_mm: 250,
};

describe("paths", () => {
  it("gives the paper's start errors (DESIGN.md §5)", () => {
    expect(signedErrorMm(circle, [-670, 620])).toBeCloseTo(50, 9);
    expect(signedErrorMm(circle, [-670, 520])).toBeCloseTo(-50, 9);
    expect(signedErrorMm(line, [-725, 400])).toBeCloseTo(-93.57, 2);
    expect(signedErrorMm(line, [-720, 215])).toBeCloseTo(89.49, 2);
  });
  it("samples points on the path", () => {
    const [ys, zs] = samplePath(circle, 36);
    for (let i = 0; i < ys.length; i++) {
      expect(signedErrorMm(circle, [ys[i] as number, zs[i] as number])).toBeCloseTo(0, 9);
    }
    const [ly, lz] = samplePath(line, 10);
    expect(ly[0]).toBeCloseTo(-810, 9);
    expect(Math.hypot((ly[10] as number) + 810, (lz[10] as number) - 290)).toBeCloseTo(250, 9);
  });
  it("needs 83.8 mm/s for 8 cycles/min on the 100 mm circle", () => {
    expect(cycleLengthMm(circle)).toBeCloseTo(628.32, 2);
    expect(speedForCadenceMmS(circle, 8)).toBeCloseTo(83.78, 2);
  });
  it("places the knee at the thigh length from O and the calf length from the pedal", () => {
    const knee = kneeYZ([-670, 470], 650, 450);
    expect(knee).not.toBeNull();
    const [ky, kz] = knee as [number, number];
    expect(Math.hypot(ky, kz)).toBeCloseTo(650, 9);
    expect(Math.hypot(ky + 670, kz - 470)).toBeCloseTo(450, 9);
    expect(kneeYZ([-2000, 0], 650, 450)).toBeNull();
  });
});

describe("the approach", () => {
  it("ends at the path's start: P₀ of the line, the top of the circle", () => {
    expect(pathStart(line)).toEqual([0, -810, 290]);
    expect(pathStart(circle)).toEqual([0, -670, 570]);
  });
  it("takes the controller's trapezoidal time (controller/approach.py)", () => {
    // From the simulated robot's rest (the circle's right-most point) to P₀: 300 mm.
    const { lengthMm, durationS } = approachOf([0, -570, 470], line, 30);
    expect(lengthMm).toBeCloseTo(300, 9);
    expect(durationS).toBeCloseTo(300 / 30 + 30 / 50, 9);
    // Too short to reach the speed: a triangle, 2·√(L/a).
    expect(approachOf([0, -810, 280], line, 30).durationS).toBeCloseTo(2 * Math.sqrt(10 / 50), 9);
    expect(approachOf([0, -810, 290], line, 30)).toEqual({ lengthMm: 0, durationS: 0 });
  });
});
