import { describe, expect, it } from "vitest";
import {
  currentSegment, currentSegmentText, newSegmentForm, plannedMarks, plannedStarts, rpmToSpeedMmS, segmentBody, segmentForm,
  segmentProblems, segmentStartsFromTelemetry, speedToRpm, totalSeconds,
} from "./segments";

const CIRCLE_MM = 2 * Math.PI * 100; // r = 100 mm
const LINE_MM = 2 * 250; // there and back along 250 mm

describe("segments", () => {
  it("converts cadence and pedal speed both ways", () => {
    // 10 rpm on a 100 mm circle: 628.3 mm per cycle, 104.7 mm/s.
    expect(rpmToSpeedMmS(10, CIRCLE_MM)).toBeCloseTo(104.72, 2);
    expect(speedToRpm(50, LINE_MM)).toBeCloseTo(6, 9);
    expect(speedToRpm(rpmToSpeedMmS(7.5, CIRCLE_MM), CIRCLE_MM)).toBeCloseTo(7.5, 9);
  });

  it("builds the controller's segment from a form row and back", () => {
    const row = { ...newSegmentForm("passive", "2"), cadence_rpm: "6", direction: "cw" as const, label: "Loosen" };
    const spec = segmentBody(row, "motomed", LINE_MM);
    expect(spec).toEqual({ training: "passive", duration_s: 120, label: "Loosen", direction: "cw", speed_mm_s: 50 });
    expect(segmentBody(row, "cpm", LINE_MM).direction).toBeUndefined();
    const back = segmentForm(spec, LINE_MM);
    expect([back.training, back.minutes, back.cadence_rpm, back.direction, back.label]).toEqual(["passive", "2", "6", "cw", "Loosen"]);
    // A field of another mode is not sent: the controller would refuse it.
    const assisted = segmentBody({ ...row, training: "active_assisted", min_speed_mm_s: "25" }, "motomed", LINE_MM);
    expect(assisted.speed_mm_s).toBeUndefined();
    expect(assisted.min_speed_mm_s).toBe(25);
  });

  it("names the row and field of each problem", () => {
    const rows = [newSegmentForm("active", "0"), { ...newSegmentForm("passive", "3"), cadence_rpm: "100" }];
    const keys = segmentProblems(rows, CIRCLE_MM, 250).map((p) => p.key);
    expect(keys).toEqual(["segments.0.duration_s", "segments.1.speed_mm_s"]);
    expect(segmentProblems([], CIRCLE_MM)[0]?.key).toBe("segments");
    expect(segmentProblems([newSegmentForm("active", "5")], CIRCLE_MM)).toEqual([]);
  });

  it("tells the current segment and the time left from the segment events", () => {
    const segments = [
      { training: "passive" as const, duration_s: 120 },
      { training: "active_assisted" as const, duration_s: 300, label: "Push" },
      { training: "active" as const, duration_s: 60 },
    ];
    const marks = [
      { index: 0, training: "passive" as const, label: "", direction: null, time_s: 4 },
      { index: 1, training: "active_assisted" as const, label: "Push", direction: null, time_s: 124 },
    ];
    expect(currentSegment(marks, segments, 2)).toBeNull();
    const now = currentSegment(marks, segments, 124 + 108);
    expect(now).toEqual({ index: 1, count: 3, training: "active_assisted", label: "Push", leftS: 192 });
    expect(currentSegmentText(now!)).toBe("2 of 3 · Active-assisted “Push” · 3:12 left");
    expect(totalSeconds(segments)).toBe(480);
    expect(plannedStarts(segments)).toEqual([0, 120, 420]);
    // Without events: the planned starts from when the first began.
    expect(currentSegment(plannedMarks(segments, 4), segments, 4 + 430)).toMatchObject({ index: 2, leftS: 50 });
  });

  it("places a stored session's segment starts after its approach", () => {
    const t = [0, 1, 2, 3, 4, 5, 100, 200];
    const phase = [3, 3, 3, 4, 4, 4, 5, 1];
    const segments = [{ duration_s: 60 }, { duration_s: 120 }, { duration_s: 60 }];
    expect(segmentStartsFromTelemetry(t, phase, segments)).toEqual([3, 63, 183]);
    expect(segmentStartsFromTelemetry(t.slice(0, 6), phase.slice(0, 6), segments)).toEqual([3, null, null]);
    expect(segmentStartsFromTelemetry([0, 1], [3, 3], segments)).toEqual([null, null, null]);
  });
});
