"""Benchmarks: each module measures one speed target and prints medians from one run."""
