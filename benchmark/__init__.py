"""Re-running the StaQ paper's experiments through RL-Zoo.

- :mod:`benchmark.grid`: a job's identity, its directory, and the zoo command line (one function);
- :mod:`benchmark.presets`: the ``smoke``, ``cpu``, ``paper`` and ``ablation-m`` grids;
- :mod:`benchmark.launchers`: the DONE/FAILED marker protocol, local processes and Ray tasks;
- :mod:`benchmark.run`: ``python -m benchmark.run`` (resumable runner with a live progress display);
- :mod:`benchmark.report`: ``python -m benchmark.report`` (tables vs the paper's Table 2, curves,
  stability and oscillation, memory ablation).

See ``benchmark/README.md``.
"""
