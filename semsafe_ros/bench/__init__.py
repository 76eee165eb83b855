"""Benchmarks behind `semsafe bench <name>` (one module per benchmark, see cli/bench.py)."""
