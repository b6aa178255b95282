"""Benchmarks of sb3-demer (``python -m benchmarks.run``): they print numbers and write ``results.json``."""
