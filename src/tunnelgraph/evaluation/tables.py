"""Formatting of the paper-comparison tables shared by the CLI, `run`'s summary, `compare`, the
report and tools/paper_tables.py: one "mean ± std" rule, the paper's Table I and II values, and
Table I with both of its statistics in both units."""

from __future__ import annotations

from typing import Any

import numpy as np

AXES = ("lateral", "vertical", "axial")
# metrics.json key of Table II measured the paper's way (through the light section)
PAPER_KEY = "checkpoint_error_paper_mm"

# Table II of the paper, mm (mean, std): x (width -> lateral), y, z (-> vertical, axial: assumed)
PAPER_II: dict[str, tuple[tuple[int, int], ...]] = {
    "none": ((675, 360), (59, 38), (139, 55)),
    "sequential": ((212, 138), (55, 33), (127, 91)),
}

# Table I of the paper (mean, std) as printed, captioned deg; per variant: no stabilisation
# (raw), stabilised (stab). Its outlier threshold of 0.3 rad only acts if the values are rad
# (SEED_NOTES, "Readings that matter"): we compare with the rad reading.
PAPER_I: dict[str, tuple[float, float]] = {"raw": (0.17, 0.10), "stab": (0.14, 0.08)}
PAPER_I_COMPARED_UNIT = "rad"


def fmt(x: float | None, digits: int = 0) -> str:
    return "—" if x is None else f"{x:.{digits}f}"


def checkpoint_stats(
    m: dict[str, Any], key: str = "checkpoint_error_mm"
) -> dict[str, tuple[float | None, float | None]]:
    """Per axis (mean, std) of a metrics.json's checkpoint error (mm), `key` the pose-only
    `checkpoint_error_mm` or the paper's way `checkpoint_error_paper_mm`; the std is None with
    fewer than two checkpoint sections (a sample std of one value is undefined); (None, None)
    when the metric is absent (null)."""
    ck = m.get(key)
    if not ck:
        return {a: (None, None) for a in AXES}
    one = (ck.get("n_sections") or 0) < 2
    return {a: (ck[a]["mean"], None if one else ck[a]["std"]) for a in AXES}


def cell(mean: float | None, std: float | None, digits: int = 0) -> str:
    """ "mean ± std" (mm unless told), "—" for what is missing."""
    return "—" if mean is None else f"{mean:.{digits}f} ± {fmt(std, digits)}"


MeanStd = tuple[float | None, float | None]


def table_one_rows(by_variant: dict[str, Any]) -> list[tuple[str, dict[str, MeanStd]]]:
    """Table I rows from a metrics.json's `direction_angle_deg.by_variant`: (label, {variant:
    (mean, std)}) for the caption's mean angle and the body text's per-window std, each in deg
    and rad."""
    rows = []
    for label, key_deg, key_rad in (
        ("mean angle of d to d̄", ("mean", "std"), ("mean_rad", "std_rad")),
        ("std of inlier d per window", "inlier_std_deg", "inlier_std_rad"),
    ):
        for unit, key in (("deg", key_deg), ("rad", key_rad)):
            vals: dict[str, MeanStd] = {}
            for v, b in by_variant.items():
                if isinstance(key, tuple):
                    vals[v] = (b.get(key[0]), b.get(key[1]))
                else:
                    s = b.get(key) or {}
                    vals[v] = (s.get("mean"), s.get("std"))
            rows.append((f"ours, {label} ({unit})", vals))
    return rows


def table_one(by_variant: dict[str, Any]) -> str:
    """Markdown Table I: both statistics in deg and rad beside the paper's values read both ways
    (the rad reading is the one compared with)."""
    lines = [
        "| Table I | no stabilisation | stabilised |",
        "|---|---|---|",
    ]
    for label, vals in table_one_rows(by_variant):
        digits = 2 if "(deg)" in label else 4
        cells = [cell(*vals.get(v, (None, None))[:2], digits) for v in ("raw", "stab")]
        lines.append(f"| {label} | {cells[0]} | {cells[1]} |")
    deg, rad = [], []
    for v in ("raw", "stab"):
        m, sd = PAPER_I[v]
        deg.append(f"{m:.2f} ± {sd:.2f} deg ({np.radians(m):.4f} ± {np.radians(sd):.4f} rad)")
        rad.append(f"{m:.2f} ± {sd:.2f} rad ({np.degrees(m):.1f} ± {np.degrees(sd):.1f} deg)")
    for unit, cells in (("deg", deg), ("rad", rad)):
        note = ", compared" if unit == PAPER_I_COMPARED_UNIT else ""
        lines.append(f"| paper, read as {unit}{note} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines) + "\n"
