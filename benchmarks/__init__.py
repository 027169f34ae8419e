"""Benchmarks and the results pages they write; run one from the checkout root as ``python -m benchmarks.NAME``."""
