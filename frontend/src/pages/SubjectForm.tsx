/**
 * Create or edit a subject: the pseudonymous code, the paper's Table 2 measurements (height,
 * weight, thigh and calf length), sex, birth year, affected side, diagnosis and notes; on
 * creation optionally the identifying details, which are stored apart (never in a draft).
 *
 * What is typed is kept as a draft in localStorage until it is saved, so a reload loses nothing.
 */
import { useEffect, useLayoutEffect, useMemo, useState } from "preact/hooks";
import { api, type ApiError } from "../api/client";
import type { Subject, SubjectCreate, SubjectUpdate } from "../api/types";
import { ErrorNotice } from "../components/ErrorNotice";
import { NumberField, numberText, parseNumber } from "../components/NumberField";
import { clearDraft, loadDraft, saveDraft } from "../lib/drafts";
import { field, numberProblem, textProblem } from "../lib/fields";
import { navigate } from "../lib/router";
import { useAction, useApi } from "../lib/useApi";

interface Form {
  code: string;
  sex: string;
  birth_year: string;
  height_mm: string;
  weight_kg: string;
  thigh_length_mm: string;
  calf_length_mm: string;
  rom_hip_flexion_deg: string;
  rom_hip_extension_deg: string;
  rom_knee_flexion_deg: string;
  rom_knee_extension_deg: string;
  affected_side: string;
  spasm_response: string;
  diagnosis: string;
  notes: string;
}

interface Identity {
  full_name: string;
  date_of_birth: string;
  contact: string;
}

const ROM = [
  ["rom_hip_flexion_deg", "Hip flexion, most", "120"], ["rom_hip_extension_deg", "Hip extension, most", "30"],
  ["rom_knee_flexion_deg", "Knee flexion, most", "135"], ["rom_knee_extension_deg", "Knee extension (least flexion)", "0"],
] as const;
const NUMBERS = ["birth_year", "height_mm", "weight_kg", "thigh_length_mm", "calf_length_mm", ...ROM.map(([name]) => name)] as const;
const TEXTS = ["diagnosis", "notes"] as const;

/** What the spasm choice does (controller.safety; the plan's safety may override it). */
const SPASM_EXPLAIN = "What the robot does when it detects a spasm in this subject's sessions; a plan may choose otherwise.";

function formOf(subject: Subject | null): Form {
  return {
    code: subject?.code ?? "",
    sex: subject?.sex ?? "",
    birth_year: numberText(subject?.birth_year),
    height_mm: numberText(subject?.height_mm),
    weight_kg: numberText(subject?.weight_kg),
    thigh_length_mm: numberText(subject?.thigh_length_mm),
    calf_length_mm: numberText(subject?.calf_length_mm),
    rom_hip_flexion_deg: numberText(subject?.rom_hip_flexion_deg),
    rom_hip_extension_deg: numberText(subject?.rom_hip_extension_deg),
    rom_knee_flexion_deg: numberText(subject?.rom_knee_flexion_deg),
    rom_knee_extension_deg: numberText(subject?.rom_knee_extension_deg),
    affected_side: subject?.affected_side ?? "none",
    spasm_response: subject?.spasm_response ?? "hold",
    diagnosis: subject?.diagnosis ?? "",
    notes: subject?.notes ?? "",
  };
}

function problems(form: Form): Record<string, string> {
  const out: Record<string, string> = {};
  const code = textProblem(field("SubjectCreate", "code"), form.code, true);
  if (code) out.code = code;
  for (const name of NUMBERS) {
    const problem = numberProblem(field("SubjectCreate", name), form[name], false);
    if (problem) out[name] = problem;
  }
  for (const name of TEXTS) {
    const problem = textProblem(field("SubjectCreate", name), form[name], false);
    if (problem) out[name] = problem;
  }
  return out;
}

function payload(form: Form): Omit<SubjectCreate, "identity"> {
  const sex = form.sex === "" ? null : (form.sex as NonNullable<SubjectCreate["sex"]>);
  return {
    code: form.code.trim(),
    sex,
    birth_year: parseNumber(form.birth_year),
    height_mm: parseNumber(form.height_mm),
    weight_kg: parseNumber(form.weight_kg),
    thigh_length_mm: parseNumber(form.thigh_length_mm),
    calf_length_mm: parseNumber(form.calf_length_mm),
    rom_hip_flexion_deg: parseNumber(form.rom_hip_flexion_deg),
    rom_hip_extension_deg: parseNumber(form.rom_hip_extension_deg),
    rom_knee_flexion_deg: parseNumber(form.rom_knee_flexion_deg),
    rom_knee_extension_deg: parseNumber(form.rom_knee_extension_deg),
    affected_side: form.affected_side as SubjectCreate["affected_side"],
    spasm_response: form.spasm_response as NonNullable<SubjectCreate["spasm_response"]>,
    diagnosis: form.diagnosis.trim() || null,
    notes: form.notes.trim() || null,
  };
}

function changes(before: Subject, form: Form): SubjectUpdate {
  const after = payload(form);
  const out: Record<string, unknown> = {};
  for (const [key, value] of Object.entries(after)) {
    if ((before as unknown as Record<string, unknown>)[key] !== value) out[key] = value;
  }
  return out as SubjectUpdate;
}

export function SubjectFormPage({ subjectId }: { subjectId: number | null }) {
  const existing = useApi(
    (signal) =>
      subjectId === null
        ? Promise.resolve(null)
        : api.get("/api/v1/subjects/{subject_id}", { path: { subject_id: subjectId }, signal }),
    [subjectId],
  );
  const draftName = subjectId === null ? "subject.new" : `subject.${subjectId}`;
  const [form, setForm] = useState<Form | null>(null);
  const [restored, setRestored] = useState(false);
  const [identity, setIdentity] = useState<Identity>({ full_name: "", date_of_birth: "", contact: "" });
  const action = useAction();

  useEffect(() => {
    if (existing.loading || form !== null) return;
    const draft = loadDraft<Form>(draftName);
    if (draft) {
      setForm({ ...formOf(existing.data), ...draft });
      setRestored(true);
    } else {
      setForm(formOf(existing.data));
    }
  }, [existing.loading, existing.data]);

  // Saved as the render commits, not after the next paint (useEffect): text typed just before
  // a reload or a closed tab is in the draft too.
  useLayoutEffect(() => {
    if (form !== null) saveDraft(draftName, form);
  }, [form]);

  const found = useMemo(() => (form ? problems(form) : {}), [form]);
  const server = action.error?.fieldMessages() ?? {};

  if (existing.error) return <main class="page"><ErrorNotice error={existing.error} action="load the subject" /></main>;
  if (form === null) return <main class="page"><p aria-busy="true">Loading…</p></main>;

  const set = (name: keyof Form) => (value: string) => setForm({ ...form, [name]: value });
  const discard = () => {
    clearDraft(draftName);
    setForm(formOf(existing.data));
    setRestored(false);
  };

  const submit = (event: Event) => {
    event.preventDefault();
    if (Object.keys(found).length > 0) return;
    void action.run(async () => {
      let saved: Subject;
      if (existing.data) {
        saved = await api.patch("/api/v1/subjects/{subject_id}", {
          path: { subject_id: existing.data.id },
          body: changes(existing.data, form),
        });
      } else {
        const body: SubjectCreate = { ...payload(form) };
        if (identity.full_name.trim()) {
          body.identity = {
            full_name: identity.full_name.trim(),
            date_of_birth: identity.date_of_birth || null,
            contact: identity.contact.trim() || null,
          };
        }
        saved = await api.post("/api/v1/subjects", { body });
      }
      clearDraft(draftName);
      navigate(`/subjects/${saved.id}`);
    });
  };

  const invalid = Object.keys(found).length > 0;
  return (
    <main class="page narrow">
      <h1>{existing.data ? `Edit subject ${existing.data.code}` : "New subject"}</h1>
      {restored ? (
        <p class="notice" role="status">
          Your unsaved input was restored.{" "}
          <button type="button" class="link" onClick={discard}>Discard it</button>
        </p>
      ) : null}
      <form onSubmit={submit} noValidate aria-label="Subject">
        <fieldset>
          <legend>Record (pseudonymous)</legend>
          <TextField label="Code (pseudonym, no names)" name="code" value={form.code} onInput={set("code")}
            problem={found.code ?? server.code} required />
          <div class="row">
            <div class="field">
              <label for="subject-sex">Sex</label>
              <select id="subject-sex" value={form.sex} onChange={(e) => set("sex")((e.currentTarget as HTMLSelectElement).value)}>
                <option value="">not recorded</option>
                {(field("SubjectCreate", "sex").enum ?? []).map((v) => <option value={String(v)}>{String(v)}</option>)}
              </select>
            </div>
            <NumberField label="Birth year" name="birth_year" schema={field("SubjectCreate", "birth_year")} step="1"
              value={form.birth_year} onInput={set("birth_year")} serverError={server.birth_year} />
            <div class="field">
              <label for="subject-side">Affected side</label>
              <select id="subject-side" value={form.affected_side}
                onChange={(e) => set("affected_side")((e.currentTarget as HTMLSelectElement).value)}>
                {(field("SubjectCreate", "affected_side").enum ?? []).map((v) => <option value={String(v)}>{String(v)}</option>)}
              </select>
            </div>
            <div class="field explained">
              <label for="subject-spasm">On a spasm<span class="field-symbol"> — spasm_response</span></label>
              <span id="subject-spasm-explain" class="field-explain" role="tooltip">{SPASM_EXPLAIN}</span>
              <select id="subject-spasm" value={form.spasm_response} aria-describedby="subject-spasm-explain" title={SPASM_EXPLAIN}
                onChange={(e) => set("spasm_response")((e.currentTarget as HTMLSelectElement).value)}>
                <option value="hold">Hold: stop and hold, then resume</option>
                <option value="release">Release: back off a little, slowly, then hold</option>
                <option value="reverse">Reverse: back off, then go on the other way</option>
              </select>
            </div>
          </div>
        </fieldset>
        <fieldset>
          <legend>Measurements (paper, Table 2)</legend>
          <div class="row">
            <NumberField label="Height" unit="mm" name="height_mm" schema={field("SubjectCreate", "height_mm")}
              value={form.height_mm} onInput={set("height_mm")} serverError={server.height_mm} />
            <NumberField label="Weight" unit="kg" name="weight_kg" schema={field("SubjectCreate", "weight_kg")}
              value={form.weight_kg} onInput={set("weight_kg")} serverError={server.weight_kg} />
            <NumberField label="Thigh length" unit="mm" name="thigh_length_mm" schema={field("SubjectCreate", "thigh_length_mm")}
              value={form.thigh_length_mm} onInput={set("thigh_length_mm")} serverError={server.thigh_length_mm} />
            <NumberField label="Calf length" unit="mm" name="calf_length_mm" schema={field("SubjectCreate", "calf_length_mm")}
              value={form.calf_length_mm} onInput={set("calf_length_mm")} serverError={server.calf_length_mm} />
          </div>
        </fieldset>
        <fieldset>
          <legend>Range of motion (set by the therapist)</legend>
          <div class="row wrap">
            {ROM.map(([name, label, norm]) => (
              <NumberField label={label} unit="°" name={name} schema={field("SubjectCreate", name)}
                value={form[name]} onInput={set(name)} serverError={server[name]} hint={`empty: the norm, ${norm}°`} />
            ))}
          </div>
          <p class="muted">Hip 0° with the thigh hanging straight down; knee 0° straight. Planning refuses a path beyond these
            limits, and a running session stops a few degrees past them. Norms: AAOS.</p>
        </fieldset>
        <fieldset>
          <legend>Clinical</legend>
          <TextField label="Diagnosis" name="diagnosis" value={form.diagnosis} onInput={set("diagnosis")}
            problem={found.diagnosis ?? server.diagnosis} />
          <div class={`field${found.notes ? " invalid" : ""}`}>
            <label for="subject-notes">Notes</label>
            <textarea id="subject-notes" rows={4} value={form.notes}
              onInput={(e) => set("notes")((e.currentTarget as HTMLTextAreaElement).value)} />
            {found.notes ? <div class="help"><span class="field-error">Notes: {found.notes}</span></div> : null}
          </div>
        </fieldset>
        {existing.data ? null : (
          <fieldset>
            <legend>Identifying details (optional, stored apart, never in a draft)</legend>
            <div class="row">
              <div class="field">
                <label for="identity-name">Full name</label>
                <input id="identity-name" autocomplete="off" value={identity.full_name}
                  onInput={(e) => setIdentity({ ...identity, full_name: (e.currentTarget as HTMLInputElement).value })} />
              </div>
              <div class="field">
                <label for="identity-dob">Date of birth</label>
                <input id="identity-dob" type="date" value={identity.date_of_birth}
                  onInput={(e) => setIdentity({ ...identity, date_of_birth: (e.currentTarget as HTMLInputElement).value })} />
              </div>
              <div class="field">
                <label for="identity-contact">Contact</label>
                <input id="identity-contact" autocomplete="off" value={identity.contact}
                  onInput={(e) => setIdentity({ ...identity, contact: (e.currentTarget as HTMLInputElement).value })} />
              </div>
            </div>
          </fieldset>
        )}
        <ErrorNotice error={action.error as ApiError | null} action="save the subject" />
        <div class="form-actions">
          <button type="submit" class="primary big" disabled={action.busy || invalid}>
            {action.busy ? "Saving…" : existing.data ? "Save changes" : "Create subject"}
          </button>
          {invalid ? <span class="field-error" role="status">Correct the marked fields first.</span> : null}
          <button type="button" onClick={() => navigate(existing.data ? `/subjects/${existing.data.id}` : "/subjects")}>
            Cancel
          </button>
        </div>
      </form>
    </main>
  );
}

function TextField(props: {
  label: string;
  name: string;
  value: string;
  onInput: (value: string) => void;
  problem?: string | undefined;
  required?: boolean;
}) {
  const id = `subject-${props.name}`;
  return (
    <div class={`field${props.problem ? " invalid" : ""}`}>
      <label for={id}>{props.label}</label>
      <input id={id} name={props.name} value={props.value} required={props.required}
        aria-invalid={props.problem ? "true" : "false"} aria-describedby={`${id}-help`}
        onInput={(e) => props.onInput((e.currentTarget as HTMLInputElement).value)} />
      <div class="help" id={`${id}-help`}>
        {props.problem ? <span class="field-error" role="status">{props.label}: {props.problem}</span> : null}
      </div>
    </div>
  );
}
