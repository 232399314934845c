"""The experiment harness: in-process closed loops of the autopilot's core against the simulated
LAUV (:mod:`experiments.closed_loop`), the paper's reproduction (``lauv-reproduce``,
:mod:`experiments.reproduce`) and the figures both it and ``lauv-sitl`` draw
(:mod:`experiments.report`). It imports the simulator's physics, so it lives outside the flight
software (``autopilot/`` never imports ``sim_vehicle``)."""
