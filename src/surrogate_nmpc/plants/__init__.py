"""Built-in plants: the paper's three benchmarks."""
