"""HE-LRR controller: the FPVC control loop, its pure maths core and the robot adapters.

Layout (dependencies point downwards only; nothing here imports ``backend``):

- pure core, no I/O: ``kinematics``, ``device`` (device-file model), ``trajectory``, ``fpvc``,
  ``kalman``, ``features``, ``safety``, ``states``, ``telemetry`` (sample layout)
- adapters: ``robot`` (the Robot protocol, ``SimRobot``, the virtual patient, drivers),
  ``loop`` (the asyncio runner), ``experiments`` (the paper's experiments), ``cli``
"""
