"""Simulator tracks, vehicle dynamics, driver and scenarios."""
