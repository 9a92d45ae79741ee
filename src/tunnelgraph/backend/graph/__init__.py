"""The joint factor graph (`--method graph`): factor families (`families.py`), custom factors
(`factors.py`), build / optimise / read out (`solve.py`)."""

from .families import FAMILIES, GraphInput, ablation_switches, gravity_in_camera
from .solve import calibrated_sections, solve_graph

__all__ = [
    "FAMILIES",
    "GraphInput",
    "ablation_switches",
    "calibrated_sections",
    "gravity_in_camera",
    "solve_graph",
]
