"""The backend's side of live sessions (DESIGN.md §1, §3).

- ``hub``: the registry of connected robots (one live link per robot), session commands relayed
  to controllers with their answers, robot presence, the grace period of a lost link.
- ``endpoint``: the robot-link WebSocket ``/api/v1/robot/link`` (hello, telemetry with acks,
  events, summary, status).
- ``live``: fan-out of decimated telemetry, status and events to browsers, in-process or
  through Redis pub/sub between workers.

The browser-facing routes are ``backend.api.routes.live`` (WebSockets) and
``backend.api.routes.session_control`` (start/pause/resume/stop/estop/reset); the 3-D view
proxy is ``backend.viser_proxy``.
"""
