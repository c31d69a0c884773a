"""Experiments above the layers: the closed-loop evaluation, the world-model gate evaluation, the benches and the
demo, with their reports and plots."""
