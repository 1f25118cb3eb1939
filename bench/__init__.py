"""Benchmarks of the ecplan engine and service (issue 7).

Run from a checkout (the package is not installed with ecplan):

    python -m bench.paper          # paper tasks: engine vs baseline, linear solvers
    python -m bench.throughput     # K jobs through the real service, 1 vs 2 workers

Every solve runs in a fresh child process (``python -m bench.child``) so that timings and
peak memory are per solve and nothing is cached between runs.
"""
