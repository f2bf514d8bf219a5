/** A secret the API returns once (a generated password, a token): shown with a copy button. */
export function Secret({ label, value, onDone }: { label: string; value: string; onDone: () => void }) {
  return (
    <div class="secret" role="status" data-testid="secret">
      <p><strong>{label}</strong> — shown this once: copy it now.</p>
      <code class="secret-value">{value}</code>
      <div>
        <button type="button" onClick={() => void navigator.clipboard?.writeText(value)}>Copy</button>{" "}
        <button type="button" onClick={onDone}>Done</button>
      </div>
    </div>
  );
}
