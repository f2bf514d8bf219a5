/**
 * The robots' link status (online, state, session), polled for every page that shows it: the
 * header's emergency stop and the session setup's robot list.
 */
import { useEffect, useState } from "preact/hooks";
import { api } from "../api/client";
import type { RobotLink } from "../api/types";

const POLL_MS = 3000;
type Listener = (links: RobotLink[]) => void;
const listeners = new Set<Listener>();
let links: RobotLink[] = [];
let timer: number | null = null;

async function poll(): Promise<void> {
  try {
    const answer = await api.get("/api/v1/link/robots");
    links = answer.items;
    for (const listener of listeners) listener(links);
  } catch {
    // A failed poll keeps the last answer; pages show their own request errors.
  }
}

function start(): void {
  if (timer !== null) return;
  void poll();
  timer = window.setInterval(() => void poll(), POLL_MS);
}

function stop(): void {
  if (timer !== null && listeners.size === 0) {
    window.clearInterval(timer);
    timer = null;
  }
}

/** Every registered robot's link status, refreshed every few seconds. */
export function useRobotLinks(): RobotLink[] {
  const [value, setValue] = useState<RobotLink[]>(links);
  useEffect(() => {
    listeners.add(setValue);
    start();
    return () => {
      listeners.delete(setValue);
      stop();
    };
  }, []);
  return value;
}

export function refreshRobotLinks(): void {
  void poll();
}

/** A robot that is moving or may move: running or paused with a session. */
export function isActive(link: RobotLink): boolean {
  return link.online && (link.state === "running" || link.state === "paused");
}
