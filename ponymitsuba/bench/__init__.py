"""Benchmarks: ratios against a baseline measured in the same run, never timed tests."""
