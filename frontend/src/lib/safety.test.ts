import { describe, expect, it } from "vitest";
import { safetyDisplay } from "./safety";

describe("safetyDisplay", () => {
  it("shows the plain words first and keeps the code and figures as technical details", () => {
    const text = { title: "Force too high", happened: "The force went above the limit.", todo: "Check the patient's leg." };
    const shown = safetyDisplay("mcf_limit", "|MCF| 182.5 N above the limit 180 N", 182.5, 180, text);
    expect(shown.title).toBe("Force too high");
    expect(shown.happened).toBe(text.happened);
    expect(shown.todo).toBe(text.todo);
    expect(shown.technical).toBe("mcf_limit: |MCF| 182.5 N above the limit 180 N (value 182.5, threshold 180.0)");
  });
  it("never shows a bare code as the title when the words are missing", () => {
    const shown = safetyDisplay("deadline_streak", "10 consecutive control deadlines missed", null, null, null);
    expect(shown.title).toBe("Safety event (deadline_streak)");
    expect(shown.happened).toBe("10 consecutive control deadlines missed");
    expect(shown.technical).toBe("deadline_streak: 10 consecutive control deadlines missed");
  });
});
