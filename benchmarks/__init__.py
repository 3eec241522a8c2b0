"""Benchmarks; each writes JSON (and a PNG where it helps) under benchmarks/results/."""
