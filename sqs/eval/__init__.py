"""Occupancy and detection metrics."""
