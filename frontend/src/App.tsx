/** The application shell: sign-in gate, header with navigation and emergency stop, routes. */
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
import { isActive, useRobotLinks } from "./lib/robots";
import { linkClick, match, navigate, useLocation } from "./lib/router";
import { AccountPage } from "./pages/Account";
import { AdminPage } from "./pages/Admin";
import { LiveSessionPage } from "./pages/LiveSession";
import { LoginPage } from "./pages/Login";
import { ParticipationPage } from "./pages/Participation";
import { QuestionnairePage } from "./pages/Questionnaire";
import { ReportPage } from "./pages/Report";
import { SessionSetupPage } from "./pages/SessionSetup";
import { SessionsPage } from "./pages/Sessions";
import { SubjectFormPage } from "./pages/SubjectForm";
import { SubjectPage } from "./pages/Subject";
import { SubjectsPage } from "./pages/Subjects";

onUnauthorized((error) => setUser(null, error.message));

function Route({ path }: { path: string }) {
  let params: Record<string, string> | null;
  if (path === "/" || path === "/subjects") return <SubjectsPage />;
  if (path === "/subjects/new") return <SubjectFormPage subjectId={null} />;
  if ((params = match("/subjects/:id/edit", path))) return <SubjectFormPage subjectId={Number(params.id)} />;
  if ((params = match("/subjects/:id/participation", path)))
    return <ParticipationPage subjectId={Number(params.id)} />;
  if ((params = match("/subjects/:id", path))) return <SubjectPage subjectId={Number(params.id)} />;
  if (path === "/participation") return <ParticipationPage subjectId={null} />;
  if (path === "/sessions") return <SessionsPage />;
  if (path === "/sessions/new") return <SessionSetupPage />;
  if ((params = match("/sessions/:id/live", path))) return <LiveSessionPage sessionId={Number(params.id)} />;
  if ((params = match("/sessions/:id/questionnaire", path)))
    return <QuestionnairePage sessionId={Number(params.id)} />;
  if ((params = match("/sessions/:id/report", path))) return <ReportPage sessionId={Number(params.id)} />;
  if (path === "/admin") return <AdminPage />;
  if (path === "/account") return <AccountPage />;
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
  const links = useRobotLinks();
  const active = links.filter(isActive);
  const nav = [
    { href: "/subjects", label: "Subjects" },
    { href: "/sessions", label: "Sessions" },
    { href: "/participation", label: "Models" },
    ...(canRunSessions(user) ? [{ href: "/sessions/new", label: "Plan a session" }] : []),
    ...(user?.role === "admin" ? [{ href: "/admin", label: "Admin" }] : []),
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
        {active.map((link) => (
          <EStopButton robotId={link.robot_id} robotName={link.name} compact />
        ))}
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

  useEffect(() => {
    void checkSession();
    document.addEventListener("click", linkClick);
    return () => document.removeEventListener("click", linkClick);
  }, []);

  useEffect(() => {
    if (!checked) return;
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
