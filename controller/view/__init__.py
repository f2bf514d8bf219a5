"""The 3-D view of the robot: a viser server in a process of its own, fed by the controller.

- ``linkage``: every point of the linkage for drawing (pure).
- ``snapshot``: the immutable ``ViewSnapshot`` the controller publishes (≤ 60 Hz) and the typed
  ``ViewRequest`` union the GUI sends back, with their compact wire encodings.
- ``scene``: draws a snapshot into a viser server (read-only).
- ``gui``: the GUI panel; every callback only enqueues a ``ViewRequest``.
- ``process``: the view process (``python -m controller.view``) and ``ViewProcess``, the
  controller's non-blocking handle on it.

Only ``linkage`` and ``snapshot`` are imported by the controller's own code paths; viser is
imported by ``scene``, ``gui`` and the view process alone.
"""
