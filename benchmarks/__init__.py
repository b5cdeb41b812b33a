"""Benchmarks of scourwatch; ``make bench`` runs them all and writes BENCHMARKS.md."""
