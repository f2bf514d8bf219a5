/**
 * Every page of the UI's router, in matching order (a literal segment before a `:param` of the
 * same place). Reloading or bookmarking any of them must serve the UI: the backend answers
 * index.html for their first segments (backend/frontend_static.py, CLIENT_ROUTES), and
 * tests/backend/test_frontend_static.py reads this list to check every one.
 */
export const ROUTES = [
  "/",
  "/login",
  "/subjects",
  "/subjects/new",
  "/subjects/:id/edit",
  "/subjects/:id/participation",
  "/subjects/:id/progress",
  "/subjects/:id",
  "/participation",
  "/sessions",
  "/sessions/new",
  "/sessions/:id/live",
  "/sessions/:id/questionnaire",
  "/sessions/:id/report",
  "/admin",
  "/audit",
  "/account",
  "/patient",
] as const;

export type RoutePattern = (typeof ROUTES)[number];
