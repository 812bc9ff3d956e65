"""Benchmark equations, written once as array code over state/input arrays (see `ops`)."""
