"""tunnelgraph: joint factor-graph adjustment of two-UAV light-section tunnel surveys."""

__version__ = "0.1.0"
