/** The application shell: sign-in gate, header with navigation and emergency stop, routes. */
import type { VNode } from "preact";
import { useEffect, useState } from "preact/hooks";
import { onUnauthorized } from "./api/client";
import { EStopButton } from "./components/EStop";
import {
  IDLE_WARNING_S,
  canRunSessions,
  checkSession,
  idleRemainingS,
  markActivity,
  setUser,
  signOut,
  useAuth,
} from "./lib/auth";
import { LatchNotice } from "./components/RobotState";
import { isActive, isLatched, useLiveState } from "./lib/robots";
import { linkClick, match, navigate, useLocation } from "./lib/router";
import { AccountPage } from "./pages/Account";
import { ROUTES, type RoutePattern } from "./routes";
import { AdminPage } from "./pages/Admin";
import { AuditLogPage } from "./pages/AuditLog";
import { LiveSessionPage } from "./pages/LiveSession";
import { LoginPage } from "./pages/Login";
import { PatientScreenPage } from "./pages/PatientScreen";
import { ParticipationPage } from "./pages/Participation";
import { ProgressPage } from "./pages/Progress";
import { QuestionnairePage } from "./pages/Questionnaire";
import { ReportPage } from "./pages/Report";
import { SessionSetupPage } from "./pages/SessionSetup";
import { SessionsPage } from "./pages/Sessions";
import { SubjectFormPage } from "./pages/SubjectForm";
import { SubjectPage } from "./pages/Subject";
import { SubjectsPage } from "./pages/Subjects";

onUnauthorized((error) => setUser(null, error.message));

const PATIENT_PATH: RoutePattern = "/patient";

type Params = Record<string, string>;

/** The page of each route (the sign-in page is the shell's, below). */
const PAGES: Record<Exclude<RoutePattern, "/login" | "/patient">, (params: Params) => VNode> = {
  "/": () => <SubjectsPage />,
  "/subjects": () => <SubjectsPage />,
  "/subjects/new": () => <SubjectFormPage subjectId={null} />,
  "/subjects/:id/edit": (p) => <SubjectFormPage subjectId={Number(p.id)} />,
  "/subjects/:id/participation": (p) => <ParticipationPage subjectId={Number(p.id)} />,
  "/subjects/:id/progress": (p) => <ProgressPage subjectId={Number(p.id)} />,
  "/subjects/:id": (p) => <SubjectPage subjectId={Number(p.id)} />,
  "/participation": () => <ParticipationPage subjectId={null} />,
  "/sessions": () => <SessionsPage />,
  "/sessions/new": () => <SessionSetupPage />,
  "/sessions/:id/live": (p) => <LiveSessionPage sessionId={Number(p.id)} />,
  "/sessions/:id/questionnaire": (p) => <QuestionnairePage sessionId={Number(p.id)} />,
  "/sessions/:id/report": (p) => <ReportPage sessionId={Number(p.id)} />,
  "/admin": () => <AdminPage />,
  "/audit": () => <AuditLogPage />,
  "/account": () => <AccountPage />,
};

function Route({ path }: { path: string }) {
  for (const pattern of ROUTES) {
    if (pattern === "/login" || pattern === "/patient") continue;
    const params = pattern === "/" ? (path === "/" ? {} : null) : match(pattern, path);
    if (params) return PAGES[pattern](params);
  }
  return (
    <main class="page">
      <h1>Page not found</h1>
      <p>
        There is no page at <code>{path}</code>. <a href="/subjects">Go to the subjects</a>.
      </p>
    </main>
  );
}

function IdleWarning() {
  const [remaining, setRemaining] = useState(Number.POSITIVE_INFINITY);
  useEffect(() => {
    const timer = window.setInterval(() => {
      const left = idleRemainingS();
      setRemaining(left);
      if (left <= 0) void signOut("You were signed out after a long time without activity.");
    }, 1000);
    return () => window.clearInterval(timer);
  }, []);
  if (remaining > IDLE_WARNING_S) return null;
  return (
    <div class="idle-warning" role="alertdialog" aria-live="assertive" aria-label="Idle logoff">
      <p>
        No activity for a while: you will be signed out in <strong>{Math.max(0, Math.ceil(remaining))} s</strong>.
      </p>
      <button type="button" class="primary" onClick={() => { markActivity(); setRemaining(Number.POSITIVE_INFINITY); }}>
        Stay signed in
      </button>
    </div>
  );
}

function Header({ path }: { path: string }) {
  const { user } = useAuth();
  const live = useLiveState();
  const robots = [...live.robots.values()];
  const active = robots.filter(isActive);
  const latched = robots.filter(isLatched);
  const nav = [
    { href: "/subjects", label: "Subjects" },
    { href: "/sessions", label: "Sessions" },
    { href: "/participation", label: "Models" },
    ...(canRunSessions(user) ? [{ href: "/sessions/new", label: "Plan a session" }] : []),
    ...(user?.role === "admin" ? [{ href: "/admin", label: "Admin" }, { href: "/audit", label: "Audit log" }] : []),
    { href: "/account", label: "Account" },
  ];
  return (
    <header class="app-header">
      <a class="brand" href="/subjects">HE-LRR Studio</a>
      <nav aria-label="Main">
        {nav.map((item) => (
          <a href={item.href} aria-current={path === item.href || (item.href !== "/sessions" && path.startsWith(item.href + "/") && item.href !== "/sessions/new") ? "page" : undefined}>
            {item.label}
          </a>
        ))}
      </nav>
      <div class="header-right">
        {active.map((robot) => (
          <EStopButton robotId={robot.robot_id} robotName={robot.name} compact />
        ))}
        {latched.map((robot) => <LatchNotice robot={robot} compact />)}
        <span class="who">
          {user?.display_name || user?.username} <span class="role">{user?.role}</span>
        </span>
        <button type="button" onClick={() => void signOut("You signed out.").then(() => navigate("/login"))}>
          Sign out
        </button>
      </div>
    </header>
  );
}

export function App() {
  const { user, checked } = useAuth();
  const { path } = useLocation();

  // The patient's screen signs nobody in: its token is its only credential.
  const patientScreen = path === PATIENT_PATH;
  useEffect(() => {
    if (patientScreen) return undefined;
    void checkSession();
    document.addEventListener("click", linkClick);
    return () => document.removeEventListener("click", linkClick);
  }, []);

  useEffect(() => {
    if (!checked || patientScreen) return;
    if (!user && path !== "/login") {
      const next = location.pathname + location.search;
      navigate(`/login?next=${encodeURIComponent(next)}`, true);
    } else if (user && path === "/login") {
      const next = new URLSearchParams(location.search).get("next");
      // A sign-out's own navigation to /login can race this effect and leave ?next=/login:
      // going "next" there would keep a signed-in user on the login page.
      const usable = next && next.startsWith("/") && !next.startsWith("//") && !next.startsWith("/login");
      navigate(usable ? next : "/subjects", true);
    }
  }, [user, checked, path]);

  if (patientScreen) return <PatientScreenPage />;
  if (!checked) return <main class="page"><p aria-busy="true">Loading…</p></main>;
  if (!user || path === "/login") return <LoginPage />;
  return (
    <>
      <a class="skip-link" href="#main">Skip to content</a>
      <Header path={path} />
      <div id="main">
        <Route path={path} />
      </div>
      <IdleWarning />
    </>
  );
}
