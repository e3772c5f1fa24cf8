"""Benchmarks (`fsd bench NAME`): results go to docs/benchmarks.md with the command and machine."""
