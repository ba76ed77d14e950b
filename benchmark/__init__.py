"""Re-running the StaQ paper's experiments through RL-Zoo.

- :mod:`benchmark.grid`: a job's identity, its directory, and the zoo command line (one function);
- :mod:`benchmark.presets`: the named grids (``smoke``, ``cpu``, ``cpu-staq-paper``, ``paper``, ...);
- :mod:`benchmark.launchers`: the DONE/FAILED marker protocol, local processes and Ray tasks;
- :mod:`benchmark.run`: ``python -m benchmark.run`` (resumable runner with a live progress display);
- :mod:`benchmark.baselines`: ``python -m benchmark.baselines`` (the uniform-random policy and every constant
  action, evaluated as the agents are);
- :mod:`benchmark.paper`: the paper's Table 2;
- :mod:`benchmark.aggregate`: rliable's aggregate metrics on normalised scores;
- :mod:`benchmark.report`: ``python -m benchmark.report`` (tables vs the paper's Table 2 and the baselines,
  aggregates, curves, stability and oscillation, memory ablation), written whole through
  :mod:`benchmark.atomicdir`.

See ``benchmark/README.md``.
"""
