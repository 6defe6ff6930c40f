"""Rollouts, batching, scenarios and their files."""
