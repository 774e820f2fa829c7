"""Benchmarks: `make bench` runs every `benchmarks/bench_*.py` (each in its own process,
so that peak memory is its own) and writes `benchmarks/results/latest.{json,md}`."""
