"""protocol: the experiment protocol of Sec. IV-E..VII -- grids of runs (local pool or Ray), tuning,
the endpoints, the statistics, the report's tables and figures, and the predicate-corruption stress
test.  It reads the task registry in ``predicates`` and the run folders; it never imports an
algorithm (each run is its own ``run.py`` process).
"""
