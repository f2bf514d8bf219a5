/**
 * The two ratings asked beside the paper's five feelings at a session's end: exertion on the
 * Borg CR10 scale (0–10, half steps at the low end where the scale has them) and pain on a
 * 0–10 numeric rating scale. Both optional: left empty, nothing is stored for them.
 */

/** The CR10's steps offered, with the scale's verbal anchors where it has one. */
export const BORG_CR10: { value: number; anchor: string }[] = [
  { value: 0, anchor: "nothing at all" },
  { value: 0.5, anchor: "very, very weak" },
  { value: 1, anchor: "very weak" },
  { value: 2, anchor: "weak" },
  { value: 3, anchor: "moderate" },
  { value: 4, anchor: "" },
  { value: 5, anchor: "strong" },
  { value: 6, anchor: "" },
  { value: 7, anchor: "very strong" },
  { value: 8, anchor: "" },
  { value: 9, anchor: "" },
  { value: 10, anchor: "extremely strong" },
];

const PAIN: { value: number; anchor: string }[] = Array.from({ length: 11 }, (_, value) => ({
  value,
  anchor: value === 0 ? "no pain" : value === 10 ? "worst imaginable" : "",
}));

function Scale(props: {
  name: string;
  legend: string;
  help: string;
  steps: { value: number; anchor: string }[];
  value: number | null;
  onChange: (value: number | null) => void;
}) {
  return (
    <fieldset class="rating-scale" data-testid={`scale-${props.name}`}>
      <legend>{props.legend}</legend>
      <p class="help">{props.help}</p>
      <div class="rating-steps">
        {props.steps.map((step) => (
          <label class={`rating-step${props.value === step.value ? " on" : ""}`} title={step.anchor || undefined}>
            <input type="radio" name={props.name} value={String(step.value)} checked={props.value === step.value}
              onChange={() => props.onChange(step.value)} />
            <span class="rating-value">{step.value}</span>
            {step.anchor ? <span class="rating-anchor">{step.anchor}</span> : null}
          </label>
        ))}
      </div>
      {props.value !== null ? (
        <button type="button" class="link" onClick={() => props.onChange(null)}>Clear (not asked)</button>
      ) : null}
    </fieldset>
  );
}

export function ExertionPainFields(props: {
  borg: number | null;
  pain: number | null;
  onBorg: (value: number | null) => void;
  onPain: (value: number | null) => void;
}) {
  return (
    <>
      <Scale name="borg_cr10" legend="Exertion — Borg CR10 (optional)" steps={BORG_CR10} value={props.borg} onChange={props.onBorg}
        help="How hard was the work for the legs? 0 nothing at all … 10 extremely strong." />
      <Scale name="pain_nrs" legend="Pain — 0 to 10 (optional)" steps={PAIN} value={props.pain} onChange={props.onPain}
        help="Any pain during the session? 0 no pain … 10 the worst pain imaginable." />
    </>
  );
}
