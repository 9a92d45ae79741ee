"""Formatting of the checkpoint-error tables shared by the CLI, `run`'s summary, `compare` and
the report: one "mean ± std" rule, the paper's Table II values."""

from __future__ import annotations

from typing import Any

AXES = ("lateral", "vertical", "axial")

# Table II of the paper, mm (mean, std): x (width -> lateral), y, z (-> vertical, axial: assumed)
PAPER_II: dict[str, tuple[tuple[int, int], ...]] = {
    "none": ((675, 360), (59, 38), (139, 55)),
    "sequential": ((212, 138), (55, 33), (127, 91)),
}


def fmt(x: float | None, digits: int = 0) -> str:
    return "—" if x is None else f"{x:.{digits}f}"


def checkpoint_stats(m: dict[str, Any]) -> dict[str, tuple[float | None, float | None]]:
    """Per axis (mean, std) of a metrics.json's checkpoint error (mm); the std is None with
    fewer than two checkpoint sections (a sample std of one value is undefined)."""
    ck = m["checkpoint_error_mm"]
    one = (ck.get("n_sections") or 0) < 2
    return {a: (ck[a]["mean"], None if one else ck[a]["std"]) for a in AXES}


def cell(mean: float | None, std: float | None) -> str:
    """ "mean ± std" in mm, "—" for what is missing."""
    return "—" if mean is None else f"{mean:.0f} ± {fmt(std)}"
