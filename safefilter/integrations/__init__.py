"""Adapters to benchmarks and policy libraries that safefilter does not depend on (optional extras, lazy imports)."""
