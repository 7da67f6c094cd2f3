"""Benchmarks that print JSON: ``python -m clipmesh.bench <name> --json``.

Each benchmark compares within one run where a comparison is meaningful; none asserts a time.
"""
