/**
 * Drafts kept in localStorage, so nothing a therapist typed is lost to a reload, a crash or a
 * sign-out. Keys are namespaced per user; drafts hold pseudonymous data only (never a
 * subject's identifying details).
 */
const PREFIX = "helrr.draft.";

let owner = "anonymous";

/** Drafts from now on belong to this user (set at sign-in). */
export function setDraftOwner(userId: number | null): void {
  owner = userId === null ? "anonymous" : `u${userId}`;
}

function key(name: string): string {
  return `${PREFIX}${owner}.${name}`;
}

export function loadDraft<T>(name: string): T | null {
  try {
    const text = localStorage.getItem(key(name));
    return text === null ? null : (JSON.parse(text) as T);
  } catch {
    return null;
  }
}

export function saveDraft(name: string, value: unknown): void {
  try {
    localStorage.setItem(key(name), JSON.stringify(value));
  } catch {
    // Storage full or disabled: the form still works, only the draft is not kept.
  }
}

export function clearDraft(name: string): void {
  try {
    localStorage.removeItem(key(name));
  } catch {
    // As above.
  }
}
