"""Benchmarks of hydra-db: run them all with `python -m benchmarks` (see benchmarks/__main__.py)."""
