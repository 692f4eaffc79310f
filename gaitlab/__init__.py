"""gaitlab: interactive gait tuning for quadruped robots."""

__version__ = "0.1.0"
