"""Evaluation against a simulated survey's ground truth (`metrics.py`: metrics.json), the
side-by-side comparison of methods and the ablation (`compare.py`), table formatting
(`tables.py`)."""
