import { describe, expect, it } from "vitest";
import { evaluationRows, fig11Series, metricText, modelDescriptions, selectionEstimate } from "./participation";

const interval = (value: number, low: number, high: number) => ({ value, low, high });

describe("evaluationRows", () => {
  it("reads the backend's rows with their intervals and skips malformed ones", () => {
    const rows = evaluationRows({
      models: { "pso-bp": "7-9-1 network trained by PSO", majority: 7 },
      rows: [
        { model: "pso-bp", subject: "S1", n_sessions: 12, repeats: 5, mae: interval(0.4, 0.3, 0.5), within_05: interval(0.75, 0.5, 0.9) },
        { subject: "S1" },
        "junk",
        { model: "majority", subject: "S1", n_sessions: 12, repeats: 5, mae: { value: "x" } },
      ],
    });
    expect(rows.map((r) => r.model)).toEqual(["pso-bp", "majority"]);
    expect(rows[0]?.metrics.mae).toEqual(interval(0.4, 0.3, 0.5));
    expect(rows[0]?.metrics.within_05?.value).toBe(0.75);
    expect(rows[1]?.metrics.mae).toBeUndefined();
    expect(rows[1]?.n_sessions).toBe(12);
  });

  it("gives nothing for a version without an evaluation", () => {
    expect(evaluationRows(null)).toEqual([]);
    expect(evaluationRows({ rows: "no" })).toEqual([]);
  });

  it("keeps only text model descriptions", () => {
    expect(modelDescriptions({ models: { a: "one", b: 2 } })).toEqual({ a: "one" });
    expect(modelDescriptions(undefined)).toEqual({});
  });
});

describe("metricText", () => {
  it("shows shares as percent and errors in points, each with its interval", () => {
    expect(metricText(interval(0.834, 0.64, 0.93), "share")).toBe("83 % [64–93]");
    expect(metricText(interval(0.3149, 0.22, 0.4), "points")).toBe("0.31 [0.22–0.40]");
    expect(metricText(undefined, "points")).toBe("—");
  });
});

describe("fig11Series", () => {
  it("numbers the sessions in the order they started, with unanswered ones as gaps", () => {
    const [x, predicted, actual] = fig11Series([
      { session_id: 9, started_at: "2026-01-03T10:00:00Z", predicted_score: 3.2, actual_score: 3 },
      { session_id: 4, started_at: "2026-01-01T10:00:00Z", predicted_score: 2.1, actual_score: null },
      { session_id: 5, started_at: "2026-01-02T10:00:00Z", predicted_score: 4.0, actual_score: 5 },
    ]);
    expect(x).toEqual([1, 2, 3]);
    expect(predicted).toEqual([2.1, 4.0, 3.2]);
    expect(actual).toEqual([null, 5, 3]);
  });
});

describe("selectionEstimate", () => {
  const iv = (value: number) => ({ value, low: value - 0.1, high: value + 0.1 });
  it("reads both MAEs of the chosen model", () => {
    const s = selectionEstimate({ selection: { chosen: "ordinal", non_nested: { mae: iv(0.4) }, nested: { mae: iv(0.55) } } });
    expect(s).toEqual({ chosen: "ordinal", nonNestedMae: iv(0.4), nestedMae: iv(0.55), reason: null });
  });
  it("keeps the reason when nested cross-validation was not possible", () => {
    const s = selectionEstimate({ selection: { chosen: "ridge", nested: null, reason: "6 sessions" } });
    expect(s?.nestedMae).toBeNull();
    expect(s?.reason).toBe("6 sessions");
  });
  it("is null for an evaluation made before nested estimates existed", () => {
    expect(selectionEstimate({ rows: [] })).toBeNull();
    expect(selectionEstimate(null)).toBeNull();
  });
});
