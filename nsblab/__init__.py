"""nsblab: NSB control with actuator-saturation management for a Khepera II team."""

__version__ = "0.1.0"
