"""Thin CLI front ends; each module: add_arguments(parser), run(args) -> int."""
