"""Rollouts and the benchmark harnesses that produce the results tables."""
