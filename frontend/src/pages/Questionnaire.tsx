/**
 * The questionnaire after a session (paper §3.3): the subject's feeling, one of five, each
 * with its participation score (boredom 1, relaxation 2, excitement 3, stress 4,
 * frustration 5), the Borg CR10 exertion and a 0–10 pain rating (both optional), and a
 * comment. The answer is kept as a draft in localStorage on every change,
 * so a reload or a lost connection loses nothing; the draft is cleared once it is stored.
 */
import { useEffect, useLayoutEffect, useState } from "preact/hooks";
import { api } from "../api/client";
import type { Feeling } from "../api/types";
import { ErrorNotice } from "../components/ErrorNotice";
import { ExertionPainFields } from "../components/ExertionPainFields";
import { clearDraft, loadDraft, saveDraft } from "../lib/drafts";
import { field } from "../lib/fields";
import { dateTime } from "../lib/format";
import { navigate } from "../lib/router";
import { useAction, useApi } from "../lib/useApi";

export const FEELINGS: { feeling: Feeling; score: number; hint: string }[] = [
  { feeling: "boredom", score: 1, hint: "too easy, nothing asked of me" },
  { feeling: "relaxation", score: 2, hint: "comfortable, little effort" },
  { feeling: "excitement", score: 3, hint: "engaged, a good challenge" },
  { feeling: "stress", score: 4, hint: "hard work, straining" },
  { feeling: "frustration", score: 5, hint: "too hard, could not keep up" },
];

interface Draft {
  feeling: Feeling | null;
  comment: string;
  borg_cr10?: number | null;
  pain_nrs?: number | null;
}

export function QuestionnairePage({ sessionId }: { sessionId: number }) {
  const session = useApi((signal) => api.get("/api/v1/sessions/{session_id}", { path: { session_id: sessionId }, signal }), [sessionId]);
  // Only a session that has an answer is asked for it: a 404 would be a console error.
  const existing = useApi(
    (signal) =>
      session.data?.has_questionnaire
        ? api.get("/api/v1/sessions/{session_id}/questionnaire", { path: { session_id: sessionId }, signal })
        : Promise.resolve(null),
    [sessionId, session.data?.has_questionnaire],
  );
  const draftName = `questionnaire.${sessionId}`;
  const [draft, setDraft] = useState<Draft>(() => loadDraft<Draft>(draftName) ?? { feeling: null, comment: "" });
  const [restored] = useState(() => loadDraft<Draft>(draftName) !== null);
  const action = useAction();
  const maxComment = field("QuestionnaireIn", "comment").maxLength ?? 2000;

  // Saved as the render commits, not after the next paint (useEffect): text typed just before
  // a reload or a closed tab is in the draft too.
  useLayoutEffect(() => {
    if (draft.feeling !== null || draft.comment !== "") saveDraft(draftName, draft);
  }, [draft]);

  // An answer given before (and no draft): start from it, to change it.
  useEffect(() => {
    if (existing.data && !restored && draft.feeling === null) {
      setDraft({ feeling: existing.data.feeling, comment: existing.data.comment ?? "", borg_cr10: existing.data.borg_cr10 ?? null, pain_nrs: existing.data.pain_nrs ?? null });
    }
  }, [existing.data]);

  const submit = (event: Event) => {
    event.preventDefault();
    if (!draft.feeling) return;
    const chosen = FEELINGS.find((f) => f.feeling === draft.feeling);
    void action.run(async () => {
      await api.put("/api/v1/sessions/{session_id}/questionnaire", {
        path: { session_id: sessionId },
        body: { feeling: draft.feeling, score: chosen?.score ?? null, borg_cr10: draft.borg_cr10 ?? null, pain_nrs: draft.pain_nrs ?? null,
          comment: draft.comment.trim() || null },
      });
      clearDraft(draftName);
      navigate(`/sessions/${sessionId}/report`);
    });
  };

  const s = session.data;
  const tooLong = draft.comment.length > maxComment;
  return (
    <main class="page narrow">
      <h1>How did the session feel?</h1>
      {s ? (
        <p class="muted">
          Session {s.id} · subject {s.subject_code} · {s.status} · {dateTime(s.started_at ?? s.created_at)}
        </p>
      ) : null}
      <ErrorNotice error={session.error} action="load the session" />
      <ErrorNotice error={existing.error} action="load the earlier answer" />
      {restored ? <p class="notice" role="status">Your unsent answer was restored.</p> : null}
      {existing.data ? <p class="notice">Answered before ({existing.data.feeling}, score {existing.data.score}); sending replaces it.</p> : null}
      <form onSubmit={submit} aria-label="Questionnaire">
        <fieldset class="feelings">
          <legend>Ask the subject which word fits best</legend>
          {FEELINGS.map((f) => (
            <label class={`feeling${draft.feeling === f.feeling ? " on" : ""}`} data-testid={`feeling-${f.feeling}`}>
              <input type="radio" name="feeling" value={f.feeling} checked={draft.feeling === f.feeling}
                onChange={() => setDraft({ ...draft, feeling: f.feeling })} />
              <span class="score">{f.score}</span>
              <span class="word">{f.feeling}</span>
              <span class="hint">{f.hint}</span>
            </label>
          ))}
        </fieldset>
        <ExertionPainFields borg={draft.borg_cr10 ?? null} pain={draft.pain_nrs ?? null}
          onBorg={(value) => setDraft({ ...draft, borg_cr10: value })} onPain={(value) => setDraft({ ...draft, pain_nrs: value })} />
        <div class={`field${tooLong ? " invalid" : ""}`}>
          <label for="q-comment">Comment (optional)</label>
          <textarea id="q-comment" rows={4} value={draft.comment}
            onInput={(e) => setDraft({ ...draft, comment: (e.currentTarget as HTMLTextAreaElement).value })} />
          <div class="help">
            {tooLong ? <span class="field-error">Comment: at most {maxComment} characters</span> : <span>{draft.comment.length} / {maxComment}</span>}
          </div>
        </div>
        <ErrorNotice error={action.error} action="store the answer" />
        <div class="form-actions">
          <button type="submit" class="primary big" disabled={!draft.feeling || tooLong || action.busy}>
            {action.busy ? "Sending…" : "Store the answer"}
          </button>
          <button type="button" onClick={() => navigate(`/sessions/${sessionId}/report`)}>Later: open the report</button>
        </div>
      </form>
    </main>
  );
}
