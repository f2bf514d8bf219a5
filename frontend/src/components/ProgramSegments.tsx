/**
 * The plan's program as a list of segments (add, remove, move up/down; each with its training
 * mode, minutes, direction for MOTomed, cadence in rpm for a passive segment with the pedal
 * speed beside it, the minimum assisting speed for an active-assisted one, and a label), with
 * the program templates: load one (the clinic's and this subject's), save the list as one.
 */
import { useState } from "preact/hooks";
import { api } from "../api/client";
import type { ProgramTemplate } from "../api/types";
import { ErrorNotice } from "./ErrorNotice";
import { clock, num } from "../lib/format";
import {
  MAX_SEGMENTS, TRAININGS, TRAINING_EXPLAIN, TRAINING_LABEL, newSegmentForm, rpmToSpeedMmS, segmentBody, segmentForm,
  totalSeconds, type SegmentForm, type SegmentProblem, type Training,
} from "../lib/segments";
import { useAction, useApi } from "../lib/useApi";

export interface ProgramSegmentsProps {
  mode: "motomed" | "cpm";
  subjectId: string;
  segments: SegmentForm[];
  onChange: (segments: SegmentForm[]) => void;
  /** One cycle of the path, mm: converts cadence to pedal speed. */
  cycleMm: number;
  /** The program's passive speed, mm/s: a passive segment without a cadence runs at it. */
  passiveSpeedMmS: number;
  problems: SegmentProblem[];
  serverErrors: Record<string, string>;
}

function move<T>(items: T[], from: number, to: number): T[] {
  if (to < 0 || to >= items.length) return items;
  const out = [...items];
  const [item] = out.splice(from, 1);
  out.splice(to, 0, item as T);
  return out;
}

export function ProgramSegments(props: ProgramSegmentsProps) {
  const { mode, segments, onChange, cycleMm } = props;
  const templates = useApi(
    (signal) => api.get("/api/v1/programs", { query: { ...(props.subjectId ? { subject_id: Number(props.subjectId) } : { scope: "clinic" }), limit: 200 }, signal }),
    [props.subjectId],
  );
  const [chosen, setChosen] = useState("");
  const [name, setName] = useState("");
  const [scope, setScope] = useState<"clinic" | "subject">("subject");
  const [saved, setSaved] = useState<string | null>(null);
  const save = useAction();

  const update = (index: number, change: Partial<SegmentForm>) =>
    onChange(segments.map((s, i) => (i === index ? { ...s, ...change } : s)));
  const problemOf = (index: number, field: string) =>
    props.problems.find((p) => p.key === `segments.${index}.${field}`)?.problem ?? props.serverErrors[`segments.${index}.${field}`];
  const usable = (templates.data?.items ?? []).filter((t) => t.mode === mode);
  const load = () => {
    const template = usable.find((t) => String(t.id) === chosen);
    if (template) onChange(template.segments.map((s) => segmentForm(s, cycleMm)));
  };
  const specs = segments.map((s) => segmentBody(s, mode, cycleMm));
  const canSave = name.trim() !== "" && segments.length > 0 && props.problems.length === 0 && (scope === "clinic" || props.subjectId !== "");
  const saveTemplate = () =>
    void save.run(async () => {
      const created: ProgramTemplate = await api.post("/api/v1/programs", {
        body: { name: name.trim(), mode, segments: specs, subject_id: scope === "subject" ? Number(props.subjectId) : null },
      });
      setSaved(`Saved as “${created.name}” (${created.scope === "clinic" ? "for the clinic" : "for this subject"}).`);
      templates.reload();
    });

  return (
    <div class="program-segments" data-testid="program-segments">
      <div class="row wrap">
        <div class="field">
          <label for="program-template">Load a template</label>
          <select id="program-template" value={chosen} onChange={(e) => setChosen((e.currentTarget as HTMLSelectElement).value)}>
            <option value="">— choose —</option>
            {usable.map((t) => (
              <option value={String(t.id)}>{t.name} · {t.scope === "clinic" ? "clinic" : "this subject"} · {t.segments.length} segments, {clock(t.total_duration_s)}</option>
            ))}
          </select>
          <ErrorNotice error={templates.error} action="load the program templates" />
        </div>
        <button type="button" onClick={load} disabled={!chosen}>Load</button>
      </div>

      <ol class="segment-list">
        {segments.map((s, i) => {
          const speed = s.training === "passive"
            ? (s.cadence_rpm.trim() !== "" ? rpmToSpeedMmS(Number(s.cadence_rpm), cycleMm) : props.passiveSpeedMmS)
            : null;
          return (
            <li class="segment-row card" data-testid={`segment-${i}`} key={s.key}>
              <div class="row wrap">
                <div class="field">
                  <label for={`seg-training-${s.key}`}>Segment {i + 1}: training</label>
                  <select id={`seg-training-${s.key}`} value={s.training} title={TRAINING_EXPLAIN[s.training]}
                    onChange={(e) => update(i, { training: (e.currentTarget as HTMLSelectElement).value as Training })}>
                    {TRAININGS.map((t) => <option value={t}>{TRAINING_LABEL[t]}</option>)}
                  </select>
                  <div class="help">{TRAINING_EXPLAIN[s.training]}</div>
                </div>
                <SmallNumber id={`seg-minutes-${s.key}`} label="Time" unit="min" value={s.minutes}
                  onInput={(v) => update(i, { minutes: v })} problem={problemOf(i, "duration_s")}
                  hint={Number(s.minutes) > 0 ? clock(Number(s.minutes) * 60) : undefined} />
                {mode === "motomed" ? (
                  <div class="field">
                    <label for={`seg-direction-${s.key}`}>Direction</label>
                    <select id={`seg-direction-${s.key}`} value={s.direction}
                      onChange={(e) => update(i, { direction: (e.currentTarget as HTMLSelectElement).value as SegmentForm["direction"] })}>
                      <option value="">as it is</option>
                      <option value="ccw">Counter-clockwise</option>
                      <option value="cw">Clockwise</option>
                    </select>
                  </div>
                ) : null}
                {s.training === "passive" ? (
                  <SmallNumber id={`seg-cadence-${s.key}`} label="Cadence" unit="rpm, cycles per minute" value={s.cadence_rpm}
                    onInput={(v) => update(i, { cadence_rpm: v })} problem={problemOf(i, "speed_mm_s")}
                    hint={`pedal speed ${num(speed, 0)} mm/s${s.cadence_rpm.trim() === "" ? " (the program's passive speed)" : ""}`} />
                ) : null}
                {s.training === "active_assisted" ? (
                  <SmallNumber id={`seg-min-speed-${s.key}`} label="Minimum assisting speed" unit="V_min, mm/s" value={s.min_speed_mm_s}
                    onInput={(v) => update(i, { min_speed_mm_s: v })} problem={problemOf(i, "min_speed_mm_s")}
                    hint={s.min_speed_mm_s.trim() === "" ? "empty: 20 mm/s" : undefined} />
                ) : null}
                <div class="field">
                  <label for={`seg-label-${s.key}`}>Label</label>
                  <input id={`seg-label-${s.key}`} type="text" maxLength={60} value={s.label} placeholder="e.g. Warm up"
                    onInput={(e) => update(i, { label: (e.currentTarget as HTMLInputElement).value })} />
                </div>
              </div>
              <div class="segment-actions">
                <button type="button" onClick={() => onChange(move(segments, i, i - 1))} disabled={i === 0} aria-label={`Move segment ${i + 1} up`}>↑</button>
                <button type="button" onClick={() => onChange(move(segments, i, i + 1))} disabled={i === segments.length - 1} aria-label={`Move segment ${i + 1} down`}>↓</button>
                <button type="button" onClick={() => onChange(segments.filter((_, j) => j !== i))} aria-label={`Remove segment ${i + 1}`}>Remove</button>
              </div>
            </li>
          );
        })}
      </ol>
      <div class="row wrap">
        <button type="button" onClick={() => onChange([...segments, newSegmentForm()])} disabled={segments.length >= MAX_SEGMENTS}>Add a segment</button>
        <p class="muted" data-testid="program-total">
          {segments.length} segment{segments.length === 1 ? "" : "s"} · total {clock(totalSeconds(specs))} ({num(totalSeconds(specs) / 60, 1)} min)
        </p>
      </div>

      <details>
        <summary>Save as a template</summary>
        <div class="row wrap">
          <div class="field">
            <label for="template-name">Template name</label>
            <input id="template-name" type="text" maxLength={80} value={name} onInput={(e) => setName((e.currentTarget as HTMLInputElement).value)} />
          </div>
          <div class="field">
            <label for="template-scope">For</label>
            <select id="template-scope" value={scope} onChange={(e) => setScope((e.currentTarget as HTMLSelectElement).value as "clinic" | "subject")}>
              <option value="subject" disabled={!props.subjectId}>this subject</option>
              <option value="clinic">the clinic (every subject)</option>
            </select>
          </div>
          <button type="button" onClick={saveTemplate} disabled={!canSave || save.busy}>{save.busy ? "Saving…" : "Save template"}</button>
        </div>
        {saved && !save.error ? <p role="status" data-testid="template-saved">{saved}</p> : null}
        <ErrorNotice error={save.error} action="save the template" />
      </details>
    </div>
  );
}

function SmallNumber(props: { id: string; label: string; unit: string; value: string; onInput: (v: string) => void; problem?: string | undefined; hint?: string | undefined }) {
  return (
    <div class={`field${props.problem ? " invalid" : ""}`}>
      <label for={props.id}>{props.label}<span class="field-symbol"> — {props.unit}</span></label>
      <input id={props.id} type="number" inputMode="decimal" step="any" value={props.value} aria-invalid={props.problem ? "true" : "false"}
        onInput={(e) => props.onInput((e.currentTarget as HTMLInputElement).value)} />
      <div class="help">{props.problem ? <span class="field-error" role="status">{props.label}: {props.problem}</span> : <span>{props.hint ?? ""}</span>}</div>
    </div>
  );
}
