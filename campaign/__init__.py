"""``lauv-campaign``: evaluation campaigns over axes of settings, on one machine or a Dask cluster.

- :mod:`campaign.spec`: the TOML spec, its expansion to runs and each run's identifying hash;
- :mod:`campaign.store`: the append-only JSON Lines store of finished runs;
- :mod:`campaign.execute`: one run, in-process (the closed loop) or as a SITL process pair;
- :mod:`campaign.runner`: the runs not yet in the store, on Dask, appended as they finish;
- :mod:`campaign.stats`: aggregated tables (percentiles, Wilson intervals);
- :mod:`campaign.figures`: error envelopes, CDFs, success against an axis.
"""
