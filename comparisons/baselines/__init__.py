"""Independent reference implementations of the plants, for cross-checks and benchmarks."""
