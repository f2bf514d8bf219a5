import { describe, expect, it } from "vitest";
import { FIELDS } from "../api/fields.gen";
import { ADVANCED_PARAMS, PARAM_FIELDS } from "./params";

describe("the therapist's names of the FPVC parameters", () => {
  const all = [...PARAM_FIELDS, ...ADVANCED_PARAMS];
  it("cover every numeric FPVC parameter of the API", () => {
    const properties = FIELDS.FPVCParams.properties as Record<string, { type?: string }>;
    const numeric = Object.entries(properties).filter(([, s]) => s.type === "number").map(([name]) => name).sort();
    expect(all.map((f) => f.name).sort()).toEqual(numeric);
  });
  it("give each a plain name without the symbol, the symbol and unit, and an explanation", () => {
    for (const f of all) {
      expect(f.label).not.toContain(f.symbol);
      expect(f.label.length).toBeGreaterThan(8);
      expect(f.symbol.length).toBeGreaterThan(0);
      expect(f.unit.length).toBeGreaterThan(0);
      expect(f.explain).toMatch(/^[A-Z].{30,}\.$/);
    }
  });
  it("name F_i as the issue asks", () => {
    expect(PARAM_FIELDS[0]).toMatchObject({ name: "f_i_n", label: "Effort needed to start moving", symbol: "F_i", unit: "N" });
  });
});
