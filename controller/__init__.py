"""HE-LRR controller: the FPVC control loop, its pure maths core and the robot adapters.

Layout (dependencies point downwards only; nothing here imports ``backend``):

- pure core, no I/O: ``kinematics``, ``device`` (device-file model), ``trajectory``, ``fpvc``
  (``fpvc_params``), ``limiter``, ``kalman``, ``features``, ``safety``, ``states``,
  ``telemetry`` (sample layout); the per-tick part is compiled with mypyc when built (``core``)
- timing: ``clock`` (virtual and real time), ``realtime`` (priority, memory, GC, CPU)
- adapters: ``robot`` (the Robot protocol, ``SimRobot``, the virtual patient, drivers),
  ``loop`` (the asyncio runner), ``experiments`` (the paper's experiments), ``cli``
"""

import os as _os

from controller import core as _core

# A compiled core is used only when it was built from the sources beside it (controller.core);
# a stale one is reported by core.describe() (helrr controller logs it at start), not here: an
# import must not write to stderr.
if _os.environ.get(_core.PURE_ENV) == "1" or _core.build_state() == "stale":
    _core.install_pure_finder()
