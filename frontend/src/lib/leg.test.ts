import { describe, expect, it } from "vitest";
import { gaitCurves, jointAngles, legPoints, pathExtremes, NORM_ROM, type Leg } from "./leg";
import { samplePath } from "./path";

const standing: Leg = { thigh_mm: 430, calf_mm: 400, hip_mm: [0, 0], ankle_offset_mm: [0, 0] };
// Table 2's first subject (1720 mm) on the simulator's seat (hip −1050, 850 + 0.05 H; ankle 0.039 H).
const seated: Leg = { thigh_mm: 430, calf_mm: 400, hip_mm: [-1050, 936], ankle_offset_mm: [0, 67.08] };

describe("leg model", () => {
  it("matches the clinical zero and right-angle poses", () => {
    const down = jointAngles([0, -830], standing);
    expect(down.hip).toBeCloseTo(0, 6);
    expect(down.knee).toBeCloseTo(0, 3);
    const seatedPose = jointAngles([430, -400], standing);
    expect(seatedPose.hip).toBeCloseTo(90, 9);
    expect(seatedPose.knee).toBeCloseTo(90, 9);
  });
  it("puts the knee at the link lengths, flexed (in front of hip→ankle)", () => {
    const { hip, knee, ankle } = legPoints([300, -500], standing);
    expect(Math.hypot(knee[0] - hip[0], knee[1] - hip[1])).toBeCloseTo(430, 9);
    expect(Math.hypot(ankle[0] - knee[0], ankle[1] - knee[1])).toBeCloseTo(400, 9);
    expect(ankle[0]).toBeCloseTo(300, 9);
    expect(ankle[1]).toBeCloseTo(-500, 9);
    expect(300 * knee[1] - -500 * knee[0]).toBeGreaterThan(0);
  });
  it("keeps the reference circle within the norms for a seated Table 2 subject", () => {
    const [ys, zs] = samplePath({ kind: "circle", center_mm: [0, -670, 470], radius_mm: 100 }, 360);
    const extremes = pathExtremes(ys, zs, seated, NORM_ROM);
    expect(extremes.every((e) => e.within)).toBe(true);
    const knee = extremes.find((e) => e.what === "knee flexion");
    // controller/leg.py gives 114.3° for the same leg (tests/controller/test_leg.py).
    expect(knee?.angle).toBeCloseTo(114.3, 0);
    expect(pathExtremes(ys, zs, seated, { ...NORM_ROM, knee_flexion_deg: 100 })[2]?.within).toBe(false);
  });
});

describe("gait curves", () => {
  it("bins every sample's angles by its place on the path and counts the cycles", () => {
    const [ys, zs] = samplePath({ kind: "circle", center_mm: [0, -670, 470], radius_mm: 100 }, 100);
    const columns = { path_phase: [] as number[], pedal_y_mm: [] as number[], pedal_z_mm: [] as number[], phase: [] as number[] };
    for (let cycle = 0; cycle < 3; cycle++) {
      for (let i = 0; i < 100; i++) {
        columns.path_phase.push(i / 100);
        columns.pedal_y_mm.push(ys[i] as number);
        columns.pedal_z_mm.push(zs[i] as number);
        columns.phase.push(1);
      }
    }
    const curves = gaitCurves(columns, seated, 50);
    expect(curves.cycles).toBe(2);
    expect(curves.knee.mean[0]).toBeCloseTo((jointAngles([ys[0] as number, zs[0] as number], seated).knee
      + jointAngles([ys[1] as number, zs[1] as number], seated).knee) / 2, 9);
    expect(curves.hip.min[10]).toBeLessThanOrEqual(curves.hip.max[10] as number);
  });
});
