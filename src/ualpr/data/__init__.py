"""Datasets: the real benchmarks' on-disk formats, benchmark sets, and generated worlds."""
