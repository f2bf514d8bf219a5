/**
 * The plan page's "Patient's leg and range of motion" section: the hip's position measured at
 * set-up (empty: the default from the subject's height and the robot's seat), this session's
 * range-of-motion limits (empty: the subject's, or the clinical norms), and the leg drawn at
 * the path's extremes (LegView). The backend completes and checks the same leg
 * (backend/session_leg.py) and refuses a path or approach beyond the limits.
 */
import type { Robot, SessionCreate, Subject, TrajectorySpec } from "../api/types";
import { field, numberProblem } from "../lib/fields";
import { ANKLE_PER_HEIGHT, CALF_PER_HEIGHT, defaultHip, NORM_ROM, THIGH_PER_HEIGHT, type Leg, type Rom } from "../lib/leg";
import { num } from "../lib/format";
import { LegView } from "./LegView";
import { NumberField } from "./NumberField";

const ROM_NAMES = ["hip_flexion_deg", "hip_extension_deg", "knee_flexion_deg", "knee_extension_deg"] as const;
type RomName = (typeof ROM_NAMES)[number];
const ROM_LABELS: Record<RomName, string> = {
  hip_flexion_deg: "Hip flexion, most",
  hip_extension_deg: "Hip extension, most",
  knee_flexion_deg: "Knee flexion, most",
  knee_extension_deg: "Knee extension (least flexion)",
};

export interface LegForm {
  hip_y: string;
  hip_z: string;
  rom: Record<RomName, string>;
}

export const EMPTY_LEG_FORM: LegForm = {
  hip_y: "", hip_z: "", rom: { hip_flexion_deg: "", hip_extension_deg: "", knee_flexion_deg: "", knee_extension_deg: "" },
};

interface Seat { hip_y_mm: number; surface_z_mm: number }

function seatOf(robot: Robot | undefined): Seat | null {
  const seat = (robot?.device as { seat?: Seat | null } | null | undefined)?.seat;
  return seat && Number.isFinite(seat.hip_y_mm) && Number.isFinite(seat.surface_z_mm) ? seat : null;
}

/** The subject's limit, else the clinical norm (what an empty field means). */
function subjectRom(subject: Subject | undefined): Rom {
  const s = subject as (Subject & Partial<Record<`rom_${RomName}`, number | null>>) | undefined;
  const rom = { ...NORM_ROM };
  for (const name of ROM_NAMES) {
    const value = s?.[`rom_${name}`];
    if (typeof value === "number") rom[name] = value;
  }
  return rom;
}

function effectiveRom(form: LegForm, subject: Subject | undefined): Rom {
  const rom = subjectRom(subject);
  for (const name of ROM_NAMES) if (form.rom[name].trim() !== "") rom[name] = Number(form.rom[name]);
  return rom;
}

/** The leg the backend will complete (null: no leg model), and why not. */
export function effectiveLeg(form: LegForm, subject: Subject | undefined, robot: Robot | undefined): { leg: Leg | null; why: string } {
  if (!subject) return { leg: null, why: "Choose a subject." };
  let height = subject.height_mm;
  let thigh = subject.thigh_length_mm;
  let calf = subject.calf_length_mm;
  if (thigh == null || calf == null) {
    if (height == null) return { leg: null, why: `Subject ${subject.code} has no thigh and calf lengths nor height: no leg model, the range of motion is not checked.` };
    thigh = thigh ?? THIGH_PER_HEIGHT * height;
    calf = calf ?? CALF_PER_HEIGHT * height;
  }
  height = height ?? (thigh + calf) / (THIGH_PER_HEIGHT + CALF_PER_HEIGHT);
  let hip: [number, number];
  if (form.hip_y.trim() !== "" && form.hip_z.trim() !== "") hip = [Number(form.hip_y), Number(form.hip_z)];
  else {
    const seat = seatOf(robot);
    if (!seat) return { leg: null, why: "Enter the hip's position: the robot has not described its seat." };
    hip = defaultHip(height, seat);
  }
  return { leg: { thigh_mm: thigh, calf_mm: calf, hip_mm: hip, ankle_offset_mm: [0, ANKLE_PER_HEIGHT * height] }, why: "" };
}

export function legChecks(form: LegForm): { key: string; label: string; problem: string }[] {
  const out: { key: string; label: string; problem: string }[] = [];
  const y = form.hip_y.trim() !== "";
  const z = form.hip_z.trim() !== "";
  if (y !== z) out.push({ key: "leg.hip_mm", label: "Hip position", problem: "give both Y and Z, or neither for the seat's default" });
  for (const [key, value] of [["hip Y", form.hip_y], ["hip Z", form.hip_z]] as const) {
    if (value.trim() !== "" && !Number.isFinite(Number(value))) out.push({ key: "leg.hip_mm", label: `Hip ${key}`, problem: "not a number" });
  }
  for (const name of ROM_NAMES) {
    const problem = numberProblem(field("RomSpec", name), form.rom[name], false);
    if (problem) out.push({ key: `leg.rom.${name}`, label: ROM_LABELS[name], problem });
  }
  return out;
}

/** The plan's ``leg``: the measured hip, and the limits when any was changed (all four then). */
export function legSetupBody(form: LegForm, subject: Subject | undefined): SessionCreate["leg"] {
  const hip: [number, number] | null = form.hip_y.trim() !== "" && form.hip_z.trim() !== ""
    ? [Number(form.hip_y), Number(form.hip_z)] : null;
  const changed = ROM_NAMES.some((name) => form.rom[name].trim() !== "");
  const rom = changed ? effectiveRom(form, subject) : null;
  if (!hip && !rom) return null;
  return { hip_mm: hip, rom: rom ? { ...rom, margin_deg: rom.margin_deg ?? 5 } : null } as SessionCreate["leg"];
}

export interface LegSetupFieldsProps {
  form: LegForm;
  onChange: (form: LegForm) => void;
  subject: Subject | undefined;
  robot: Robot | undefined;
  trajectory: TrajectorySpec | null;
  serverError?: string | undefined;
}

export function LegSetupFields(props: LegSetupFieldsProps) {
  const { form, subject } = props;
  const subjectLimits = subjectRom(subject);
  const { leg, why } = effectiveLeg(form, subject, props.robot);
  const rom = effectiveRom(form, subject);
  const setRom = (name: RomName) => (value: string) => props.onChange({ ...form, rom: { ...form.rom, [name]: value } });
  return (
    <fieldset data-testid="leg-setup">
      <legend>Patient's leg and range of motion</legend>
      <div class="setup-grid">
        <div>
          <p class="muted">
            {leg
              ? `Thigh ${num(leg.thigh_mm, 0)} mm, calf ${num(leg.calf_mm, 0)} mm; hip at (${num(leg.hip_mm[0], 0)}, ${num(leg.hip_mm[1], 0)}) mm`
                + (form.hip_y.trim() !== "" ? " as measured." : " from the subject's height and the robot's seat: measure it at set-up for an exact check.")
              : why}
          </p>
          <div class="row">
            <NumberField label="Hip Y (measured)" unit="mm" name="leg.hip_y" schema={{ nullable: true, type: "number" }}
              value={form.hip_y} onInput={(v) => props.onChange({ ...form, hip_y: v })} hint="empty: the seat's default" />
            <NumberField label="Hip Z (measured)" unit="mm" name="leg.hip_z" schema={{ nullable: true, type: "number" }}
              value={form.hip_z} onInput={(v) => props.onChange({ ...form, hip_z: v })} hint="empty: the seat's default" />
          </div>
          <div class="row wrap">
            {ROM_NAMES.map((name) => (
              <NumberField label={ROM_LABELS[name]} unit="°" name={`leg.rom.${name}`} schema={field("RomSpec", name)}
                value={form.rom[name]} onInput={setRom(name)}
                hint={`empty: ${num(subjectLimits[name], 0)}° (${subject && (subject as Record<string, unknown>)[`rom_${name}`] != null ? "the subject's" : "the norm"})`} />
            ))}
          </div>
          <p class="muted">Angles: hip 0° with the thigh hanging straight down, 90° horizontal; knee 0° straight. Norms: AAOS
            (hip flexion 120°, extension 30°, knee flexion 135°, extension 0°). A running session stops (rom_limit) {num(NORM_ROM.margin_deg ?? 5, 0)}° past a limit.</p>
          {props.serverError ? <p class="field-error" role="alert">{props.serverError}</p> : null}
        </div>
        <div>
          {leg && props.trajectory ? <LegView trajectory={props.trajectory} leg={leg} rom={rom} /> : <p class="empty">{leg ? "Correct the path's values to see the leg." : why}</p>}
        </div>
      </div>
    </fieldset>
  );
}
