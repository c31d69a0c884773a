"""Benchmarks, one module per ``safefilter bench`` target; speed targets are checked here, not in timed tests.

- :mod:`~safefilter.eval.bench.kinematic`: ``check()`` latency against the PyBullet route, and its growth;
- :mod:`~safefilter.eval.bench.repair`: the OSQP repair on generated near-misses, against IPOPT;
- :mod:`~safefilter.eval.bench.data`: labelled chunks per second per core;
- :mod:`~safefilter.eval.bench.verifier`: the learned verifier's forward latency;
- :mod:`~safefilter.eval.bench.scheduler`: sequential against batched candidate scoring;
- :mod:`~safefilter.eval.bench.report`: the reports' shared header and latency figures.
"""
