"""Benchmarks (shell side: they use clocks). See companion/bench/common.py for the helpers."""
