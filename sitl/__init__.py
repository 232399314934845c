"""``lauv-sitl``: the simulator and the autopilot as child processes, flown from a ground station.

- :mod:`sitl.processes`: spawn a program in its own process group, readiness by its READY line,
  tear the whole group down;
- :mod:`sitl.gcs_client`: a minimal synchronous ground station (pymavlink's dialect over a UDP
  socket), also used by the tests;
- :mod:`sitl.mission`: the flight: wait for the surface fix, arm, GUIDED, goal, wait for arrival;
- :mod:`sitl.evaluation`: truth vs estimate from the autopilot's tlog, results.json and figure;
- :mod:`sitl.__main__`: the command line.
"""
