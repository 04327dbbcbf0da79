"""The vehicle process: one simulated quadrotor behind MAVLink 2 on UDP.

``config`` (AirframeConfig and its checks), ``physics`` (the compiled step and the body),
``streams`` (telemetry and its schedule per link), ``params`` (parameter server),
``commands`` (COMMAND_LONG and parameter messages), ``failsafe``, ``vehicle`` (the Airframe
state machine composing them), ``loop`` (event loop), ``host`` (several vehicles in one
process, one loop, their lockstep physics in one call), ``sched`` (CPU policy), ``cli``
(options and the run). Protocol: ``docs/protocol.md``.
"""
