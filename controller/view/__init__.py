"""The 3-D view of the robot: a viser server in a process of its own, fed by the controller.

- ``linkage``: every point of the linkage for drawing (pure).
- ``snapshot``: the immutable ``ViewSnapshot`` the controller publishes (≤ 60 Hz) and the typed
  ``ViewRequest`` union the GUI sends back, with their compact wire encodings.
- ``scene``: draws a snapshot into a viser server (read-only).
- ``gui``: the GUI panel; every callback only enqueues a ``ViewRequest``.
- ``process``: the view process (``python -m controller.view``) and ``ViewProcess``, the
  controller's non-blocking handle on it.

The controller imports ``linkage``, ``snapshot`` and ``process`` (for ``ViewProcess``), none of
which imports viser; ``scene`` and ``gui`` import it, and only the view process loads them.

Errors: ``snapshot.ViewProtocolError`` (a ValueError) for bytes that are not a valid message,
``process.ViewProcessError`` (a RuntimeError) when the view process cannot be started.
"""
