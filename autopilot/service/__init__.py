"""``lauv-autopilot`` as a service: the autopilot core behind MAVLink links.

The numerical core (:mod:`autopilot.core`, localizer, planner, guidance) knows nothing of sockets;
this package is the shell around it, split one concept per module:

- :mod:`~autopilot.service.links`: link URLs and asyncio UDP endpoints (loopback-only by default);
- :mod:`~autopilot.service.mavlink_peer`: one MAVLink parser/packer per ground-station peer;
- :mod:`~autopilot.service.tlog`: every message in and out as a standard ``.tlog``;
- :mod:`~autopilot.service.sim_link`: the lockstep HIL protocol towards ``lauv-sim`` (sans-I/O);
- :mod:`~autopilot.service.params` / :mod:`~autopilot.service.tuning`: the parameter protocol and
  the autopilot's parameter table, validated by the components' frozen dataclasses;
- :mod:`~autopilot.service.commander`: arming and flight modes as a state machine;
- :mod:`~autopilot.service.navigator`: surface fixes, dives, goals and routes around AutopilotCore,
  and AUTO through the mission executor (:mod:`autopilot.mission_executor`);
- :mod:`~autopilot.service.streams`: per-message telemetry intervals;
- :mod:`~autopilot.service.telemetry`: MAVLink messages built from the vehicle state;
- :mod:`~autopilot.service.failsafe`: link watchdogs (simulator, ground station);
- :mod:`~autopilot.service.gcs_protocol`: what a ground-station message does (sans-I/O);
- :mod:`~autopilot.service.service`: the asyncio wiring (also of the mission protocol,
  :class:`mission.mission_protocol.VehicleMissionServer`, and the mission's persistence).

See ``docs/autopilot.md`` for the behaviour a ground station sees.
"""
