/**
 * Plan a session: subject, robot (with its online status), mode with the trajectory's
 * parameters and a to-scale sagittal preview, direction, the FPVC parameters with the Eq. 20
 * map redrawn as they change, the program and the end (duration and/or cycle target).
 *
 * Every number is checked against the backend's own constraint (OpenAPI schema) and the
 * robot's reported hard caps before the plan can be sent; the backend checks again (reach,
 * caps) and its refusal names the field. The form is kept as a draft across reloads.
 *
 * The program is either the classic warm-up → active → cool-down or a list of segments
 * (components/ProgramSegments, with the program templates); "Repeat the last session" fills
 * the form with the subject's latest plan (GET /subjects/{id}/last-plan).
 */
import { useEffect, useLayoutEffect, useMemo, useState } from "preact/hooks";
import type uPlot from "uplot";
import { api } from "../api/client";
import type { FPVCParams, Robot, SessionCreate, Subject, TrajectorySpec } from "../api/types";
import { ProgramSegments } from "../components/ProgramSegments";
import { newSegmentForm, segmentBody, segmentForm, segmentProblems, totalSeconds, type SegmentForm } from "../lib/segments";
import { Chart } from "../components/Chart";
import { ErrorNotice } from "../components/ErrorNotice";
import { NumberField, parseNumber } from "../components/NumberField";
import { RecommendationPanel } from "../components/RecommendationPanel";
import { SagittalView } from "../components/SagittalView";
import { EMPTY_LEG_FORM, legChecks, LegSetupFields, legSetupBody, type LegForm } from "../components/LegSetup";
import { clearDraft, loadDraft, saveDraft } from "../lib/drafts";
import { defaultOf, field, numberProblem, type ModelName } from "../lib/fields";
import { clock, num } from "../lib/format";
import { linearThresholdN, sampleMap, type MapParams } from "../lib/fpvc";
import { ADVANCED_PARAMS, PARAM_FIELDS, PRESET_OVERRIDES, type ParamName } from "../lib/params";
import { approachOf, cycleLengthMm, DEFAULT_CADENCE_PER_MIN, speedForCadenceMmS } from "../lib/path";
import { LatchNotice, RobotBadge } from "../components/RobotState";
import { isLatched, useLiveState } from "../lib/robots";
import type { RobotPresence } from "../lib/live";
import { navigate, useLocation } from "../lib/router";
import { useAction, useApi } from "../lib/useApi";


interface Form {
  subject_id: string;
  robot_id: string;
  mode: "motomed" | "cpm";
  direction: "ccw" | "cw";
  center_y: string;
  center_z: string;
  radius_mm: string;
  start_y: string;
  start_z: string;
  inclination_deg: string;
  length_mm: string;
  params: Record<ParamName, string>;
  feedforward: boolean;
  feedforward_normal: boolean;
  /** classic: warm-up → active → cool-down; segments: the list below. */
  program_kind: "classic" | "segments";
  segments: SegmentForm[];
  warmup_s: string;
  cooldown_s: string;
  passive_speed_mm_s: string;
  approach_speed_mm_s: string;
  duration_s: string;
  cycle_target: string;
  period_ms: string;
  spasm_threshold_n: string;
  max_missed_deadlines: string;
  synthetic: boolean;
  leg: LegForm;
}

function text(value: unknown): string {
  return value === null || value === undefined ? "" : String(value);
}

function defaultForm(subjectId: string): Form {
  const center = defaultOf<number[]>("TrajectorySpec", "center_mm");
  const start = defaultOf<number[]>("TrajectorySpec", "start_mm");
  const params = {} as Record<ParamName, string>;
  for (const f of [...PARAM_FIELDS, ...ADVANCED_PARAMS]) params[f.name] = text(defaultOf("FPVCParams", f.name));
  return {
    subject_id: subjectId,
    robot_id: "",
    mode: "motomed",
    direction: "ccw",
    center_y: text(center[1]),
    center_z: text(center[2]),
    radius_mm: text(defaultOf("TrajectorySpec", "radius_mm")),
    start_y: text(start[1]),
    start_z: text(start[2]),
    inclination_deg: text(defaultOf("TrajectorySpec", "inclination_deg")),
    length_mm: text(defaultOf("TrajectorySpec", "length_mm")),
    params,
    feedforward: defaultOf<boolean>("FPVCParams", "feedforward"),
    feedforward_normal: defaultOf<boolean>("FPVCParams", "feedforward_normal"),
    program_kind: "classic",
    segments: [],
    warmup_s: text(defaultOf("ProgramSpec", "warmup_s")),
    cooldown_s: text(defaultOf("ProgramSpec", "cooldown_s")),
    passive_speed_mm_s: text(defaultOf("ProgramSpec", "passive_speed_mm_s")),
    approach_speed_mm_s: text(defaultOf("ProgramSpec", "approach_speed_mm_s")),
    duration_s: "600",
    cycle_target: "",
    period_ms: "2",
    spasm_threshold_n: text(defaultOf("SafetyConfig", "spasm_threshold_n")),
    max_missed_deadlines: text(defaultOf("SafetyConfig", "max_missed_deadlines")),
    synthetic: true,
    leg: EMPTY_LEG_FORM,
  };
}

/** The robot's reported hard caps (from its device file), when it has connected once. */
function robotLimits(robot: Robot | undefined): Record<string, number> {
  const device = robot?.device as { limits?: Record<string, number> } | null | undefined;
  return device?.limits ?? {};
}

function robotGeometry(robot: Robot | undefined): { l1: number; l2: number } {
  const device = robot?.device as { geometry?: Record<string, number> } | null | undefined;
  // Without a report, the default geometry of DESIGN.md §5 (l1 650 mm, l2 450 mm).
  return { l1: device?.geometry?.l1_mm ?? 650, l2: device?.geometry?.l2_mm ?? 450 };
}

function trajectoryOf(form: Form): TrajectorySpec {
  if (form.mode === "motomed") {
    return {
      kind: "circle",
      center_mm: [0, Number(form.center_y), Number(form.center_z)],
      radius_mm: Number(form.radius_mm),
    };
  }
  return {
    kind: "line",
    start_mm: [0, Number(form.start_y), Number(form.start_z)],
    inclination_deg: Number(form.inclination_deg),
    length_mm: Number(form.length_mm),
  };
}

function mapParams(form: Form): MapParams | null {
  const p = {
    f_i_n: Number(form.params.f_i_n),
    k_l_mm_per_n_s: Number(form.params.k_l_mm_per_n_s),
    v_lm_mm_s: Number(form.params.v_lm_mm_s),
    v_max_mm_s: Number(form.params.v_max_mm_s),
  };
  for (const name of ["f_i_n", "k_l_mm_per_n_s", "v_lm_mm_s", "v_max_mm_s"] as const) {
    if (numberProblem(field("FPVCParams", name), form.params[name], true)) return null;
  }
  return p;
}

interface Check {
  key: string;
  label: string;
  problem: string;
}

/** Every reason the form cannot be sent yet, each naming its field. */
function checks(form: Form, robot: Robot | undefined): Check[] {
  const out: Check[] = [];
  const need = (key: string, label: string, model: ModelName, name: string, value: string, required = true) => {
    const problem = numberProblem(field(model, name), value, required);
    if (problem) out.push({ key, label, problem });
  };
  if (!form.subject_id) out.push({ key: "subject_id", label: "Subject", problem: "choose one" });
  if (!form.robot_id) out.push({ key: "robot_id", label: "Robot", problem: "choose one" });
  if (form.mode === "motomed") {
    need("radius_mm", "Radius", "TrajectorySpec", "radius_mm", form.radius_mm);
    for (const [key, label] of [["center_y", "Centre Y"], ["center_z", "Centre Z"]] as const) {
      if (form[key].trim() === "" || !Number.isFinite(Number(form[key]))) out.push({ key, label, problem: "not a number" });
    }
  } else {
    need("inclination_deg", "Inclination", "TrajectorySpec", "inclination_deg", form.inclination_deg);
    need("length_mm", "Segment length", "TrajectorySpec", "length_mm", form.length_mm);
    for (const [key, label] of [["start_y", "Start Y"], ["start_z", "Start Z"]] as const) {
      if (form[key].trim() === "" || !Number.isFinite(Number(form[key]))) out.push({ key, label, problem: "not a number" });
    }
  }
  for (const f of [...PARAM_FIELDS, ...ADVANCED_PARAMS]) need(`params.${f.name}`, f.label, "FPVCParams", f.name, form.params[f.name]);
  need("passive_speed_mm_s", "Passive speed", "ProgramSpec", "passive_speed_mm_s", form.passive_speed_mm_s);
  need("approach_speed_mm_s", "Approach speed", "ProgramSpec", "approach_speed_mm_s", form.approach_speed_mm_s);
  if (form.program_kind === "segments") {
    const cycle = trajectoryCycleMm(form);
    out.push(...segmentProblems(form.segments, cycle, robotLimits(robot).max_pedal_speed_mm_s));
  } else {
    need("warmup_s", "Warm-up", "ProgramSpec", "warmup_s", form.warmup_s);
    need("cooldown_s", "Cool-down", "ProgramSpec", "cooldown_s", form.cooldown_s);
    need("duration_s", "Duration", "SessionCreate", "duration_s", form.duration_s, false);
    need("cycle_target", "Cycle target", "SessionCreate", "cycle_target", form.cycle_target, false);
    if (form.duration_s.trim() === "" && form.cycle_target.trim() === "") {
      out.push({ key: "duration_s", label: "Duration or cycle target", problem: "give at least one to end the session" });
    }
  }
  need("spasm_threshold_n", "Spasm threshold", "SafetyConfig", "spasm_threshold_n", form.spasm_threshold_n);
  need("max_missed_deadlines", "Missed deadlines", "SafetyConfig", "max_missed_deadlines", form.max_missed_deadlines);
  out.push(...legChecks(form.leg));
  const limits = robotLimits(robot);
  const cap = (key: string, label: string, value: string, limit: number | undefined, capName: string) => {
    if (limit !== undefined && Number(value) > limit) {
      out.push({ key, label, problem: `exceeds the robot's hard cap ${capName} = ${limit}` });
    }
  };
  cap("params.v_max_mm_s", "Speed cap", form.params.v_max_mm_s, limits.max_pedal_speed_mm_s, "max_pedal_speed_mm_s");
  cap("passive_speed_mm_s", "Passive speed", form.passive_speed_mm_s, limits.max_pedal_speed_mm_s, "max_pedal_speed_mm_s");
  cap("approach_speed_mm_s", "Approach speed", form.approach_speed_mm_s, limits.max_pedal_speed_mm_s, "max_pedal_speed_mm_s");
  if (limits.max_mcf_n !== undefined && Number(form.spasm_threshold_n) >= limits.max_mcf_n) {
    out.push({ key: "spasm_threshold_n", label: "Spasm threshold", problem: `must be below the robot's MCF cap ${limits.max_mcf_n} N` });
  }
  return out;
}

/** One cycle of the form's path, mm (0 while its values are not numbers). */
function trajectoryCycleMm(form: Form): number {
  const length = cycleLengthMm(trajectoryOf(form));
  return Number.isFinite(length) && length > 0 ? length : 0;
}

/** The form filled from a stored plan (the subject's last session), over ``base``. */
function formFromPlan(plan: SessionCreate, base: Form): Form {
  const form: Form = { ...base, params: { ...base.params }, leg: { ...base.leg } };
  form.mode = plan.mode;
  if (plan.direction) form.direction = plan.direction;
  const t = plan.trajectory as TrajectorySpec | undefined;
  if (t?.kind === "circle" && t.center_mm && t.radius_mm !== undefined) {
    form.center_y = text(t.center_mm[1]);
    form.center_z = text(t.center_mm[2]);
    form.radius_mm = text(t.radius_mm);
  } else if (t?.kind === "line" && t.start_mm) {
    form.start_y = text(t.start_mm[1]);
    form.start_z = text(t.start_mm[2]);
    form.inclination_deg = text(t.inclination_deg);
    form.length_mm = text(t.length_mm);
  }
  const params = (plan.params ?? {}) as Record<string, unknown>;
  for (const name of Object.keys(form.params) as ParamName[]) if (params[name] !== undefined) form.params[name] = text(params[name]);
  if (typeof params.feedforward === "boolean") form.feedforward = params.feedforward;
  if (typeof params.feedforward_normal === "boolean") form.feedforward_normal = params.feedforward_normal;
  const program = plan.program ?? {};
  form.warmup_s = text(program.warmup_s ?? base.warmup_s);
  form.cooldown_s = text(program.cooldown_s ?? base.cooldown_s);
  form.passive_speed_mm_s = text(program.passive_speed_mm_s ?? base.passive_speed_mm_s);
  form.approach_speed_mm_s = text(program.approach_speed_mm_s ?? base.approach_speed_mm_s);
  form.duration_s = text(plan.duration_s);
  form.cycle_target = text(plan.cycle_target);
  if (plan.period_s) form.period_ms = text(Math.round(plan.period_s * 1000));
  const safety = plan.safety as { spasm_threshold_n?: number; max_missed_deadlines?: number } | undefined;
  if (safety?.spasm_threshold_n !== undefined) form.spasm_threshold_n = text(safety.spasm_threshold_n);
  if (safety?.max_missed_deadlines !== undefined) form.max_missed_deadlines = text(safety.max_missed_deadlines);
  if (plan.robot_id) form.robot_id = String(plan.robot_id);
  if (plan.synthetic !== undefined) form.synthetic = plan.synthetic;
  const segments = plan.segments ?? [];
  form.program_kind = segments.length > 0 ? "segments" : "classic";
  form.segments = segments.map((s) => segmentForm(s, trajectoryCycleMm(form)));
  return form;
}

function body(form: Form, subject: Subject | undefined): SessionCreate {
  const segmented = form.program_kind === "segments";
  const cycle = trajectoryCycleMm(form);
  const params: Record<string, number | boolean> = {};
  for (const f of [...PARAM_FIELDS, ...ADVANCED_PARAMS]) params[f.name] = Number(form.params[f.name]);
  params.feedforward = form.feedforward;
  params.feedforward_normal = form.feedforward_normal;
  return {
    subject_id: Number(form.subject_id),
    robot_id: Number(form.robot_id),
    mode: form.mode,
    direction: form.direction,
    trajectory: trajectoryOf(form),
    params: params as unknown as FPVCParams,
    program: {
      warmup_s: segmented ? 0 : Number(form.warmup_s),
      cooldown_s: segmented ? 0 : Number(form.cooldown_s),
      passive_speed_mm_s: Number(form.passive_speed_mm_s),
      approach_speed_mm_s: Number(form.approach_speed_mm_s),
    },
    duration_s: segmented ? null : parseNumber(form.duration_s),
    cycle_target: segmented ? null : parseNumber(form.cycle_target),
    segments: segmented ? form.segments.map((s) => segmentBody(s, form.mode, cycle)) : [],
    period_s: Number(form.period_ms) / 1000,
    safety: {
      spasm_threshold_n: Number(form.spasm_threshold_n),
      max_missed_deadlines: Number(form.max_missed_deadlines),
    } as SessionCreate["safety"],
    synthetic: form.synthetic,
    leg: legSetupBody(form.leg, subject),
  };
}

/** The pedal's position in the robot's latest status, [x, y, z] mm (null without one). */
function pedalOf(link: RobotPresence | undefined): [number, number, number] | null {
  if (!link?.online) return null;
  const pedal = (link.status as { pedal_mm?: unknown } | null | undefined)?.pedal_mm;
  if (!Array.isArray(pedal) || pedal.length !== 3 || !pedal.every((c) => typeof c === "number" && Number.isFinite(c))) return null;
  return pedal as [number, number, number];
}

export function SessionSetupPage() {
  const { query } = useLocation();
  const preselect = query.get("subject") ?? "";
  const subjects = useApi((signal) => api.get("/api/v1/subjects", { query: { limit: 200 }, signal }), []);
  const robots = useApi((signal) => api.get("/api/v1/robots", { query: { limit: 200 }, signal }), []);
  const live = useLiveState();
  const draftName = "session.setup";
  const [form, setForm] = useState<Form>(() => {
    const draft = loadDraft<Form>(draftName);
    const base = defaultForm(preselect);
    if (!draft) return base;
    return { ...base, ...draft, params: { ...base.params, ...draft.params }, leg: { ...base.leg, ...draft.leg },
      subject_id: preselect || draft.subject_id };
  });
  const action = useAction();

  // Saved as the render commits, not after the next paint (useEffect): text typed just before
  // a reload or a closed tab is in the draft too.
  useLayoutEffect(() => saveDraft(draftName, form), [form]);

  // Choose the first online robot when none is chosen yet.
  useEffect(() => {
    if (form.robot_id || !robots.data) return;
    const online = robots.data.items.find((r) => live.robots.get(r.id)?.online);
    const first = online ?? robots.data.items[0];
    if (first) setForm((f) => ({ ...f, robot_id: String(first.id), synthetic: (first.device as { driver?: string } | null)?.driver !== "modbus" }));
  }, [robots.data, live.robots]);

  const robot = robots.data?.items.find((r) => String(r.id) === form.robot_id);
  const subject = subjects.data?.items.find((s) => String(s.id) === form.subject_id);
  const chosen = robot ? live.robots.get(robot.id) : undefined;
  const chosenLatched = isLatched(chosen);
  const problems = useMemo(() => {
    const found = checks(form, robot);
    // A latched robot cannot run what is planned on it: reset it first (right here).
    if (chosenLatched) found.unshift({ key: "robot_id", label: "Robot", problem: `is in ${chosen?.state === "estop" ? "EMERGENCY STOP" : "FAULT"}: reset it first` });
    return found;
  }, [form, robot, chosenLatched, chosen?.state]);
  const problemOf = (key: string) => problems.find((p) => p.key === key)?.problem;
  const server = action.error?.fieldMessages() ?? {};
  const serverOf = (key: string) => server[key] ?? server[`params.${key}`];
  const trajectory = useMemo(() => trajectoryOf(form), [form.mode, form.center_y, form.center_z, form.radius_mm,
    form.start_y, form.start_z, form.inclination_deg, form.length_mm]);
  const trajectoryValid = !problems.some((p) =>
    ["radius_mm", "center_y", "center_z", "inclination_deg", "length_mm", "start_y", "start_z"].includes(p.key));
  const geometry = robotGeometry(robot);
  // Where the chosen robot's pedal stands now (its latest status over the link): the session
  // begins with the approach from there to the path's start.
  const pedalNow = pedalOf(chosen);
  const approachSpeed = Number(form.approach_speed_mm_s);
  const approach = pedalNow && trajectoryValid && approachSpeed > 0 ? approachOf(pedalNow, trajectory, approachSpeed) : null;

  const targetCadence = form.cycle_target && form.duration_s
    ? (Number(form.cycle_target) * 60) / Number(form.duration_s)
    : DEFAULT_CADENCE_PER_MIN[form.mode];
  const cadenceSpeed = trajectoryValid ? speedForCadenceMmS(trajectory, targetCadence) : null;

  const map = mapParams(form);
  const mapData = useMemo<uPlot.AlignedData | undefined>(() => {
    if (!map) return undefined;
    const maxForce = Math.max(60, Math.ceil((linearThresholdN(map) * 2) / 10) * 10);
    const [f, v] = sampleMap(map, maxForce);
    const cadenceLine = f.map(() => cadenceSpeed);
    return [f, v, cadenceLine] as uPlot.AlignedData;
  }, [map?.f_i_n, map?.k_l_mm_per_n_s, map?.v_lm_mm_s, map?.v_max_mm_s, cadenceSpeed]);

  const set = <K extends keyof Form>(key: K, value: Form[K]) => setForm((f) => ({ ...f, [key]: value }));
  const setParam = (name: ParamName) => (value: string) => setForm((f) => ({ ...f, params: { ...f.params, [name]: value } }));
  const applyPreset = (preset: string) => {
    const base = defaultForm("").params;
    const overrides = PRESET_OVERRIDES[preset] ?? {};
    const params = { ...base };
    for (const [name, value] of Object.entries(overrides)) params[name as ParamName] = String(value);
    setForm((f) => ({ ...f, params }));
  };

  // Only on the therapist's click, only the fields the panel shows (PARAM_FIELDS).
  const applySuggestion = (suggested: Record<string, unknown>) => {
    setForm((f) => {
      const params = { ...f.params };
      for (const p of PARAM_FIELDS) {
        const value = suggested[p.name];
        if (typeof value === "number") params[p.name] = String(value);
      }
      return { ...f, params };
    });
  };

  const repeat = useAction();
  const [repeated, setRepeated] = useState<string | null>(null);
  const repeatLast = () =>
    void repeat.run(async () => {
      const plan = await api.get("/api/v1/subjects/{subject_id}/last-plan", { path: { subject_id: Number(form.subject_id) } });
      setForm((f) => formFromPlan(plan, { ...f, subject_id: f.subject_id }));
      setRepeated("The form holds the last session's plan, with the parameters it ended with.");
    });
  const cycleMm = trajectoryValid ? cycleLengthMm(trajectory) : 0;
  const segmentProblemsShown = problems.filter((p) => p.key.startsWith("segments"));
  const plannedTotalS = form.program_kind === "segments"
    ? totalSeconds(form.segments.map((s) => ({ duration_s: Number(s.minutes) * 60 })))
    : (form.duration_s ? Number(form.warmup_s) + Number(form.duration_s) + Number(form.cooldown_s) : null);

  const submit = (event: Event) => {
    event.preventDefault();
    if (problems.length > 0) return;
    void action.run(async () => {
      const session = await api.post("/api/v1/sessions", { body: body(form, subject) });
      clearDraft(draftName);
      navigate(`/sessions/${session.id}/live`);
    });
  };

  return (
    <main class="page">
      <h1>Plan a session</h1>
      <form onSubmit={submit} noValidate aria-label="Session plan" class="setup">
        <div class="setup-grid">
          <div>
            <fieldset>
              <legend>Who and where</legend>
              <div class="field">
                <label for="setup-subject">Subject</label>
                <select id="setup-subject" value={form.subject_id} onChange={(e) => set("subject_id", (e.currentTarget as HTMLSelectElement).value)}>
                  <option value="">— choose —</option>
                  {(subjects.data?.items ?? []).filter((s) => s.access === "full").map((s) => <option value={String(s.id)}>{s.code}{s.diagnosis ? ` · ${s.diagnosis}` : ""}</option>)}
                </select>
                <ErrorNotice error={subjects.error} action="load the subjects" />
              </div>
              <div class="field" role="radiogroup" aria-labelledby="robot-label">
                <span id="robot-label" class="label">Robot</span>
                {(robots.data?.items ?? []).length === 0 && robots.data ? <p class="empty">No robot is registered: an admin registers one under Admin.</p> : null}
                {(robots.data?.items ?? []).map((r) => {
                  const link = live.robots.get(r.id);
                  return (
                    <div class="robot-choice">
                    <label class="choice">
                      <input type="radio" name="robot" value={String(r.id)} checked={form.robot_id === String(r.id)}
                        onChange={() => set("robot_id", String(r.id))} />
                      <span>{r.name}</span>{" "}
                      <RobotBadge robot={link} testId={`robot-status-${r.name}`} />
                    </label>
                    <LatchNotice robot={link} />
                    </div>
                  );
                })}
                <ErrorNotice error={robots.error} action="load the robots" />
              </div>
              <label class="choice">
                <input type="checkbox" checked={form.synthetic} onChange={(e) => set("synthetic", (e.currentTarget as HTMLInputElement).checked)} />
                Simulated session (virtual patient, not a person)
              </label>
            </fieldset>

            <fieldset>
              <legend>Mode and path (sagittal plane, mm in the robot frame)</legend>
              <div class="segmented" role="radiogroup" aria-label="Mode">
                {(["motomed", "cpm"] as const).map((m) => (
                  <label class={`seg${form.mode === m ? " on" : ""}`}>
                    <input type="radio" name="mode" value={m} checked={form.mode === m} onChange={() => set("mode", m)} />
                    {m === "motomed" ? "MOTomed (circle)" : "CPM (line)"}
                  </label>
                ))}
              </div>
              {form.mode === "motomed" ? (
                <>
                  <div class="row">
                    <NumberField label="Centre Y" unit="mm" name="center_y" schema={{ nullable: false, type: "number" }}
                      value={form.center_y} onInput={(v) => set("center_y", v)} required />
                    <NumberField label="Centre Z" unit="mm" name="center_z" schema={{ nullable: false, type: "number" }}
                      value={form.center_z} onInput={(v) => set("center_z", v)} required />
                    <NumberField label="Radius" unit="mm" name="radius_mm" schema={field("TrajectorySpec", "radius_mm")}
                      value={form.radius_mm} onInput={(v) => set("radius_mm", v)} required serverError={server["trajectory.radius_mm"]} />
                  </div>
                  <div class="segmented" role="radiogroup" aria-label="Direction">
                    {(["ccw", "cw"] as const).map((d) => (
                      <label class={`seg${form.direction === d ? " on" : ""}`}>
                        <input type="radio" name="direction" value={d} checked={form.direction === d} onChange={() => set("direction", d)} />
                        {d === "ccw" ? "Counter-clockwise" : "Clockwise"}
                      </label>
                    ))}
                  </div>
                </>
              ) : (
                <>
                  <div class="row">
                    <NumberField label="Start P₀ Y" unit="mm" name="start_y" schema={{ nullable: false, type: "number" }}
                      value={form.start_y} onInput={(v) => set("start_y", v)} required />
                    <NumberField label="Start P₀ Z" unit="mm" name="start_z" schema={{ nullable: false, type: "number" }}
                      value={form.start_z} onInput={(v) => set("start_z", v)} required />
                  </div>
                  <div class="row">
                    <NumberField label="Inclination" unit="°" name="inclination_deg" schema={field("TrajectorySpec", "inclination_deg")}
                      value={form.inclination_deg} onInput={(v) => set("inclination_deg", v)} required />
                    <NumberField label="Segment length" unit="mm" name="length_mm" schema={field("TrajectorySpec", "length_mm")}
                      value={form.length_mm} onInput={(v) => set("length_mm", v)} required />
                  </div>
                  <p class="muted">CPM direction follows the force: a push moves forward along the line, a pull back.</p>
                </>
              )}
              {server.trajectory ? <p class="field-error" role="alert">Path: {server.trajectory}</p> : null}
            </fieldset>
          </div>
          <div>
            <figure class="card">
              {trajectoryValid ? (
                <SagittalView trajectory={trajectory} direction={form.mode === "motomed" ? form.direction : null}
                  thighMm={geometry.l1} calfMm={geometry.l2} height={330}
                  approachFrom={pedalNow ? [pedalNow[1], pedalNow[2]] : null}
                  label={`To-scale preview of the ${form.mode === "motomed" ? "circle" : "line"} in the sagittal plane`} />
              ) : <p class="empty">Correct the path's values to see the preview.</p>}
              <figcaption>To scale, seen from +X (Y right, Z up); grid 100 mm; {pedalNow
                ? "leg from O at the pedal's position now (the robot's latest status)."
                : "leg from O at the path's start (the robot has not said where its pedal stands)."}</figcaption>
              <p class="muted" data-testid="approach-summary">{approach
                ? `The session begins with the approach: ${num(approach.lengthMm, 0)} mm straight to the path's start, ≈ ${num(approach.durationS, 1)} s at ${num(approachSpeed, 0)} mm/s, under position control.`
                : "The session begins with the approach to the path's start from wherever the pedal stands; the robot plans it when the session starts."}</p>
            </figure>
          </div>
        </div>

        <LegSetupFields form={form.leg} onChange={(leg) => set("leg", leg)} subject={subject} robot={robot}
          trajectory={trajectoryValid ? trajectory : null} serverError={server.trajectory ?? server.leg} />

        <fieldset>
          <legend>FPVC parameters</legend>
          <RecommendationPanel subjectId={form.subject_id} mode={form.mode} current={form.params} onApply={applySuggestion} />
          <div class="row">
            <div class="field">
              <label for="setup-preset">Preset</label>
              <select id="setup-preset" onChange={(e) => applyPreset((e.currentTarget as HTMLSelectElement).value)} value="">
                <option value="">— apply a preset —</option>
                <option value="default">Defaults (paper in cm: k_l 7.5, V_lm 70)</option>
                <option value="paper-literal">Paper as printed (k_l 0.75, V_lm 7)</option>
              </select>
            </div>
          </div>
          <div class="setup-grid">
            <div>
              <div class="row wrap">
                {PARAM_FIELDS.map((f) => (
                  <NumberField label={f.label} symbol={f.symbol} unit={f.unit} explain={f.explain} name={`params.${f.name}`} schema={field("FPVCParams", f.name)}
                    value={form.params[f.name]} onInput={setParam(f.name)} required
                    serverError={problemOf(`params.${f.name}`) ?? serverOf(f.name)} />
                ))}
              </div>
              <label class="choice">
                <input type="checkbox" checked={form.feedforward} onChange={(e) => set("feedforward", (e.currentTarget as HTMLInputElement).checked)} />
                Lag/curvature feed-forward (beyond the paper)
              </label>
              <details>
                <summary>Advanced</summary>
                <div class="row wrap">
                  {ADVANCED_PARAMS.map((f) => (
                    <NumberField label={f.label} symbol={f.symbol} unit={f.unit} explain={f.explain} name={`params.${f.name}`} schema={field("FPVCParams", f.name)}
                      value={form.params[f.name]} onInput={setParam(f.name)} required serverError={serverOf(f.name)} />
                  ))}
                </div>
                <label class="choice">
                  <input type="checkbox" checked={form.feedforward_normal}
                    onChange={(e) => set("feedforward_normal", (e.currentTarget as HTMLInputElement).checked)} />
                  Feed-forward also leads the normal loop
                </label>
              </details>
            </div>
            <div data-testid="eq20-plot">
              {mapData ? (
                <Chart title="Tangential speed vs contact force (Eq. 20)" xLabel="|MCF| (N)" yLabel="|V_t| (mm/s)" data={mapData} height={240}
                  series={[{ label: "|V_t| (mm/s)", stroke: "#2563eb", width: 3 }, { label: `speed for ${num(targetCadence, 1)} cycles/min`, stroke: "#9ca3af", dash: [6, 4] }]} />
              ) : <p class="empty">Correct the parameters to see the map.</p>}
              {map ? (
                <p class="muted">
                  No speed up to F_i = {num(map.f_i_n, 1)} N; linear up to F_b = {num(linearThresholdN(map), 1)} N
                  (V_lm = {num(map.v_lm_mm_s, 0)} mm/s), then √(k_l·V_lm·(|F| − F_i)) up to the cap {num(map.v_max_mm_s, 0)} mm/s.
                </p>
              ) : null}
            </div>
          </div>
        </fieldset>

        <fieldset>
          <legend>Program and end</legend>
          <div class="row wrap">
            <div class="segmented" role="radiogroup" aria-label="Program">
              {(["classic", "segments"] as const).map((k) => (
                <label class={`seg${form.program_kind === k ? " on" : ""}`}>
                  <input type="radio" name="program_kind" value={k} checked={form.program_kind === k}
                    onChange={() => setForm((f) => ({ ...f, program_kind: k, segments: k === "segments" && f.segments.length === 0 ? [newSegmentForm("active", "10")] : f.segments }))} />
                  {k === "classic" ? "Warm-up → active → cool-down" : "Segments (a program)"}
                </label>
              ))}
            </div>
            <button type="button" onClick={repeatLast} disabled={!form.subject_id || repeat.busy} data-testid="repeat-last">
              {repeat.busy ? "Loading…" : "Repeat the last session"}
            </button>
          </div>
          {repeated && !repeat.error ? <p role="status" class="muted" data-testid="repeat-done">{repeated}</p> : null}
          <ErrorNotice error={repeat.error} action="load the last session's plan" />
          {form.program_kind === "segments" ? (
            <ProgramSegments mode={form.mode} subjectId={form.subject_id} segments={form.segments}
              onChange={(segments) => set("segments", segments)} cycleMm={cycleMm}
              passiveSpeedMmS={Number(form.passive_speed_mm_s)} problems={segmentProblemsShown} serverErrors={server} />
          ) : null}
          <div class="row wrap">
            {form.program_kind === "classic" ? (
              <>
            <NumberField label="Warm-up (passive)" unit="s" name="warmup_s" schema={field("ProgramSpec", "warmup_s")}
              value={form.warmup_s} onInput={(v) => set("warmup_s", v)} required hint={clock(Number(form.warmup_s))} />
            <NumberField label="Cool-down (passive)" unit="s" name="cooldown_s" schema={field("ProgramSpec", "cooldown_s")}
              value={form.cooldown_s} onInput={(v) => set("cooldown_s", v)} required hint={clock(Number(form.cooldown_s))} />
            <NumberField label="Active duration" unit="s" name="duration_s" schema={field("SessionCreate", "duration_s")}
              value={form.duration_s} onInput={(v) => set("duration_s", v)} hint={form.duration_s ? clock(Number(form.duration_s)) : "empty: cycles only"}
              serverError={problemOf("duration_s") ?? server.duration_s} />
            <NumberField label="Cycle target" unit="cycles" name="cycle_target" schema={field("SessionCreate", "cycle_target")} step="1"
              value={form.cycle_target} onInput={(v) => set("cycle_target", v)} hint="empty: duration only" serverError={server.cycle_target} />
              </>
            ) : null}
            <NumberField label="Passive speed" unit="mm/s" name="passive_speed_mm_s" schema={field("ProgramSpec", "passive_speed_mm_s")}
              value={form.passive_speed_mm_s} onInput={(v) => set("passive_speed_mm_s", v)} required
              serverError={problemOf("passive_speed_mm_s") ?? server["program.passive_speed_mm_s"]} />
            <NumberField label="Approach speed" unit="mm/s" name="approach_speed_mm_s" schema={field("ProgramSpec", "approach_speed_mm_s")}
              value={form.approach_speed_mm_s} onInput={(v) => set("approach_speed_mm_s", v)} required
              hint="to the path's start, first"
              serverError={problemOf("approach_speed_mm_s") ?? server["program.approach_speed_mm_s"]} />
          </div>
          <p class="muted" data-testid="program-plan-total">Planned time {plannedTotalS !== null ? `${clock(plannedTotalS)} (${num(plannedTotalS / 60, 1)} min)` : "— (until the cycle target)"}, after the approach.</p>
          {form.program_kind === "classic" ? (
            <p class="muted">Target cadence {num(targetCadence, 1)} cycles/min{cadenceSpeed ? ` ≈ ${num(cadenceSpeed, 0)} mm/s mean pedal speed` : ""}.</p>
          ) : null}
          <details>
            <summary>Safety and timing</summary>
            <div class="row wrap">
              <NumberField label="Spasm threshold" unit="N" name="spasm_threshold_n" schema={field("SafetyConfig", "spasm_threshold_n")}
                value={form.spasm_threshold_n} onInput={(v) => set("spasm_threshold_n", v)} required
                serverError={problemOf("spasm_threshold_n") ?? server["safety.spasm_threshold_n"]} />
              <NumberField label="Missed deadlines before a fault" unit="ticks in a row" name="max_missed_deadlines" step="1"
                schema={field("SafetyConfig", "max_missed_deadlines")} value={form.max_missed_deadlines}
                onInput={(v) => set("max_missed_deadlines", v)} required serverError={server["safety.max_missed_deadlines"]} />
              <div class="field">
                <label for="setup-period">Control period</label>
                <select id="setup-period" value={form.period_ms} onChange={(e) => set("period_ms", (e.currentTarget as HTMLSelectElement).value)}>
                  <option value="2">2 ms (500 Hz)</option>
                  <option value="5">5 ms (200 Hz)</option>
                  <option value="10">10 ms (100 Hz)</option>
                </select>
              </div>
            </div>
          </details>
        </fieldset>

        {problems.length > 0 ? (
          <div class="problems" role="status" aria-live="polite" data-testid="setup-problems">
            <strong>Not ready to plan:</strong>
            <ul>{problems.map((p) => <li>{p.label}: {p.problem}</li>)}</ul>
          </div>
        ) : null}
        <ErrorNotice error={action.error} action="plan the session" />
        <div class="form-actions">
          <button type="submit" class="primary big" disabled={action.busy || problems.length > 0}>
            {action.busy ? "Planning…" : "Plan session and open the live view"}
          </button>
          <button type="button" onClick={() => { clearDraft(draftName); setForm(defaultForm(preselect)); }}>Reset the form</button>
        </div>
      </form>
    </main>
  );
}
