"""`tunnelgraph compare`: every method on one survey, side by side, with the paper's Tables I
and II and (optionally) the ablation of the graph's factor families.

Table II has both checkpoint metrics per method: pose-only (`checkpoint_error_mm`: the marker
mapped through the section's true and estimated poses) and the paper's way
(`checkpoint_error_paper_mm`: located through the light section from the measurement camera's
detection, "—" on surveys without checkpoint detections). Table I (from the front-end's
travel directions, the same for every method) has both of the paper's statistics in deg and rad.

The survey's inputs are loaded once; each method (and each ablation variant) is solved and
evaluated through `solve_survey`, so its result folder is the same as `tunnelgraph solve`
writes; the table is printed and written to OUT/comparison.md and OUT/comparison.json
(atomically).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from ..config import Config, GraphConfig
from ..errors import SurveyFormatError
from ..io.atomic import write_text_atomic
from ..stages import has_truth, load_inputs, solve_survey
from .tables import AXES, PAPER_II, PAPER_KEY, cell, checkpoint_stats, fmt, table_one

log = logging.getLogger(__name__)


def with_graph(cfg: Config, graph: GraphConfig) -> Config:
    """`cfg` with another `solve.graph`."""
    return cfg.model_copy(update={"solve": cfg.solve.model_copy(update={"graph": graph})})


def ablation_variants(cfg: Config) -> list[tuple[str, Config]]:
    """(label, config) with one graph family toggled from the config's setting, for every
    family of the registry (`backend.graph.ablation_switches`)."""
    from ..backend.graph import ablation_switches

    out = []
    for f in ablation_switches():
        on = bool(getattr(cfg.solve.graph, f).enabled)
        label = f"graph, {f} {'off' if on else 'on'}"
        out.append((label, with_graph(cfg, cfg.solve.graph.toggled(f, not on))))
    return out


def _row(label: str, m: dict[str, Any]) -> dict[str, Any]:
    stats = checkpoint_stats(m)
    paper = checkpoint_stats(m, PAPER_KEY)
    joints = m.get("joints") or []
    jr = [j["joint_rotation_error_deg"] for j in joints]
    return {
        "label": label,
        "method": m["method"],
        "checkpoint_mm": {a: stats[a][0] for a in AXES},
        "checkpoint_std_mm": {a: stats[a][1] for a in AXES},
        "checkpoint_paper_mm": {a: paper[a][0] for a in AXES},
        "checkpoint_paper_std_mm": {a: paper[a][1] for a in AXES},
        "pose_rms_mm": m["pose_error_mm"]["rms"],
        "joint_rotation_deg": sum(jr) / len(jr) if jr else None,
        "nees": m["nees"]["mean"],
        "solve_seconds": m["solve_seconds"],
    }


def table(rows: list[dict[str, Any]]) -> str:
    """Markdown Table II of `compare`'s rows: per method the pose-only checkpoint error, the
    paper's way (light section), diagnostics and the paper's values."""
    lines = [
        "| method | lateral | vertical | axial | paper way: lateral / vertical / axial | "
        "pose RMS | joint rot. (deg) | NEES (6) | solve s | paper x / y / z |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ck, sd = r["checkpoint_mm"], r["checkpoint_std_mm"]
        cells = [cell(ck[a], sd[a]) for a in AXES]
        pk, ps = r.get("checkpoint_paper_mm") or {}, r.get("checkpoint_paper_std_mm") or {}
        cells.append(" / ".join(cell(pk.get(a), ps.get(a)) for a in AXES))
        paper = PAPER_II.get(r["label"])
        ptxt = " / ".join(f"{m} ± {s}" for m, s in paper) if paper else ""
        lines.append(
            f"| {r['label']} | " + " | ".join(cells) + f" | {fmt(r['pose_rms_mm'])} | "
            f"{fmt(r['joint_rotation_deg'], 2)} | {fmt(r['nees'], 1)} | "
            f"{fmt(r['solve_seconds'], 2)} | {ptxt} |"
        )
    return "\n".join(lines) + "\n"


def compare(
    cfg: Config, root: str | Path, out: str | Path, ablation: bool = False
) -> tuple[list[dict[str, Any]], str]:
    """Solve and evaluate every configured method (and the ablation); write the comparison.

    Returns (rows, markdown). Needs ground truth (the table is of errors against it)."""
    root, out = Path(root), Path(out)
    if not has_truth(root):
        raise SurveyFormatError(f"{root}: no ground truth; compare reports errors against it")
    runs: list[tuple[str, Config, Path]] = [(m, cfg, out / m) for m in cfg.solve.methods]
    if ablation:
        quiet = cfg.model_copy(
            update={
                "solve": cfg.solve.model_copy(
                    update={"output": cfg.solve.output.model_copy(update={"cloud": False})}
                )
            }
        )
        runs += [
            (label, c, out / "ablation" / label.split(", ")[1].replace(" ", "_"))
            for label, c in ablation_variants(quiet)
        ]
    inputs = load_inputs(root)  # once for every method and variant
    rows = []
    by_variant: dict[str, Any] = {}
    for label, c, folder in runs:
        method = "graph" if label.startswith("graph") else label
        log.info("compare: %s", label)
        r = solve_survey(c, inputs, method, folder)
        assert r.metrics is not None
        rows.append(_row(label, r.metrics))
        by_variant = by_variant or r.metrics["direction_angle_deg"]["by_variant"]
    md = (
        f"Checkpoint error (mm, mean ± std over the checkpoint sections) on `{root}`, pose-only "
        "and the paper's way (each marker located through the light section); the paper's "
        "Table II beside (its x taken as lateral).\n\n"
        + table(rows)
        + "\nTravel directions d (Table I; caption: angle of each inlier d to its window mean "
        "d̄; body text: std of the inlier d of each window; mean ± std):\n\n" + table_one(by_variant)
    )
    write_text_atomic(out / "comparison.md", md)
    write_text_atomic(out / "comparison.json", json.dumps(rows, indent=1))
    return rows, md
