"""The planner: a path and a speed profile from the cones the car has seen (issue #16)."""
