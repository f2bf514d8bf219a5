/**
 * The signed-in user, shared by the pages, and the idle logoff.
 *
 * Idle logoff: after IDLE_LOGOFF_S without a key press, click or touch the UI warns for
 * IDLE_WARNING_S and then signs out, so an unattended tablet does not stay signed in. A page
 * showing a live session holds the logoff off while the robot runs (`holdIdle`): the therapist
 * is watching, not typing, and the stop must stay one click away.
 */
import { useEffect, useState } from "preact/hooks";
import { CSRF_COOKIE, api, readCookie } from "../api/client";
import type { User } from "../api/types";
import { setDraftOwner } from "./drafts";

export const IDLE_LOGOFF_S = 15 * 60;
export const IDLE_WARNING_S = 60;

type Listener = () => void;
const listeners = new Set<Listener>();
let current: User | null = null;
let checked = false;
let signOutReason: string | null = null;

function notify(): void {
  for (const listener of listeners) listener();
}

export function currentUser(): User | null {
  return current;
}

export function setUser(user: User | null, reason: string | null = null): void {
  current = user;
  checked = true;
  signOutReason = user ? null : reason;
  setDraftOwner(user ? user.id : null);
  notify();
}

/** Why the last sign-out happened (expired, idle), for the login page; null after reading. */
export function takeSignOutReason(): string | null {
  const reason = signOutReason;
  signOutReason = null;
  return reason;
}

export function useAuth(): { user: User | null; checked: boolean } {
  const [, setTick] = useState(0);
  useEffect(() => {
    const listener = () => setTick((t) => t + 1);
    listeners.add(listener);
    return () => {
      listeners.delete(listener);
    };
  }, []);
  return { user: current, checked };
}

/** Ask the backend who is signed in (cookie session); null when nobody is. */
export async function checkSession(): Promise<void> {
  // Without the CSRF cookie there is no browser session to ask about (and a 401 would be logged
  // as a console error on the login page).
  if (!readCookie(CSRF_COOKIE)) {
    setUser(null);
    return;
  }
  try {
    const user = await api.get("/api/v1/auth/me");
    setUser(user);
  } catch {
    setUser(null);
  }
}

export async function signOut(reason: string | null = null): Promise<void> {
  try {
    await api.post("/api/v1/auth/logout");
  } catch {
    // Already signed out server-side (expired): the page signs out all the same.
  }
  setUser(null, reason);
}

export function canRunSessions(user: User | null): boolean {
  return user !== null && (user.role === "admin" || user.role === "therapist");
}

// --- idle logoff -------------------------------------------------------------------------------

let lastActivity = Date.now();
let holds = 0;

export function markActivity(): void {
  lastActivity = Date.now();
}

/** Keep the idle logoff from firing while the returned release has not been called. */
export function holdIdle(): () => void {
  holds += 1;
  let released = false;
  return () => {
    if (!released) {
      released = true;
      holds -= 1;
      markActivity();
    }
  };
}

/** Seconds until the idle logoff (Infinity while held). */
export function idleRemainingS(): number {
  if (holds > 0) return Number.POSITIVE_INFINITY;
  return IDLE_LOGOFF_S - (Date.now() - lastActivity) / 1000;
}

for (const name of ["keydown", "pointerdown", "touchstart", "wheel"]) {
  window.addEventListener(name, markActivity, { passive: true, capture: true });
}
