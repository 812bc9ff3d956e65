"""Benchmarks of whole closed loops: matrices of combinations, an isolating runner, tables and figures."""
