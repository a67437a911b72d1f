"""fleet-fdi monitoring service: fault detection and isolation for fuzzy Kalman filters."""

__version__ = "0.1.0"
