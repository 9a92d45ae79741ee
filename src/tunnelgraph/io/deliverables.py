"""Files of the deliverables in a result folder (layout in docs/results.md).

    RESULT/
      tunnel_frame.yaml      E <- Q_1, the alignment (radius, grade), how up and the axis were
                             found, the design fit's misfit; the design profile's file
      design_profile.txt     the design cross-section used (u v per line, m), when known
      deformation/           the lining against the design (deliver/deformation.py):
        deformation.yaml     settings, noise, deviation RMS / p95, counts
        anomalies.csv        local deformations: chainage, angle, amplitude, widths, area
        violations.csv       clearance violations by chainage
        stations.csv         convergence chords (design, measured, difference) and ovality
        map.npz              the developed map: s_edges, angle_edges (rad), median, local,
                             background (m), count, ring_shift (S, 2) m
        deviation_map.png    the developed view; stations.png the convergence and ovality
      sections.csv, sections_summary.csv, sections.dxf   cross-sections (deliver.sections)

Every file is written atomically.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ..deliver.deformation import Deformation
from ..deliver.frame import TunnelFrame
from ..errors import SurveyFormatError
from ..tunnel import Alignment, Profile
from .atomic import npz_bytes, write_bytes_atomic, write_text_atomic

Array3 = np.ndarray
TUNNEL_FRAME = "tunnel_frame.yaml"
DESIGN_PROFILE = "design_profile.txt"
DEFORMATION = "deformation"


def frame_document(tf: TunnelFrame, export: str, crs: str | None) -> dict[str, Any]:
    """tunnel_frame.yaml's content: `export` names the exports' coordinates."""
    r = tf.alignment.radius
    return {
        "exports": export,
        "crs": crs,
        "eTq": [[float(x) for x in row] for row in tf.eTq],
        "alignment": {
            "radius_m": None if r is None or not np.isfinite(r) else float(r),
            "grade": float(tf.alignment.grade),
        },
        "start_chainage_m": float(tf.start_chainage_m),
        "up_source": tf.up_source,
        "fit": tf.fit,
        "design_fit_rms_m": None if not np.isfinite(tf.rms_m) else round(float(tf.rms_m), 6),
    }


def write_frame(
    out: Path, tf: TunnelFrame, export: str, crs: str | None, profile: Profile | None
) -> None:
    """tunnel_frame.yaml and, with a design, design_profile.txt."""
    doc = frame_document(tf, export, crs)
    write_text_atomic(out / TUNNEL_FRAME, yaml.safe_dump(doc, sort_keys=False))
    if profile is not None:
        pts = profile.polyline()
        head = f"# design profile {profile.name}: u (left +) v (above the invert), m\n"
        head += f"# centre {profile.center_u:.9f} {profile.center_v:.9f}\n"
        body = "".join(f"{u:.6f} {v:.6f}\n" for u, v in pts)
        write_text_atomic(out / DESIGN_PROFILE, head + body)
    else:
        (out / DESIGN_PROFILE).unlink(missing_ok=True)


def read_design_profile(folder: Path) -> Profile | None:
    """The design profile a result folder was delivered with (design_profile.txt), None when
    it has none; SurveyFormatError naming the file and line."""
    from ..tunnel import profile_from_polyline

    path = Path(folder) / DESIGN_PROFILE
    if not path.exists():
        return None
    centre = None
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        if line.startswith("# centre"):
            try:
                centre = tuple(float(x) for x in line.split()[2:4])
            except ValueError:
                raise SurveyFormatError(f"{path}: line {n}: centre: not two numbers") from None
            continue
        if not line.strip() or line.startswith("#"):
            continue
        try:
            u, v = (float(x) for x in line.split())
        except ValueError:
            raise SurveyFormatError(f"{path}: line {n}: expected two numbers 'u v'") from None
        rows.append((u, v))
    if len(rows) < 3 or centre is None or len(centre) != 2:
        raise SurveyFormatError(f"{path}: needs a '# centre u v' line and at least 3 points")
    pts = np.array(rows, float)
    return profile_from_polyline(pts, len(pts), center=(centre[0], centre[1]), name=path.name)


def read_tunnel_cloud(folder: Path) -> tuple[Array3, Array3]:
    """(points (N, 3) in the exports' frame, (N, 3) chainage, offset, height) of a result
    folder's cloud.ply; SurveyFormatError when it has no tunnel coordinates."""
    from .results import read_ply

    path = Path(folder) / "cloud.ply"
    if not path.exists():
        raise SurveyFormatError(f"{path}: missing (solve with solve.output.cloud: true)")
    rec = read_ply(path)
    names = rec.dtype.names or ()
    missing = [k for k in ("chainage_m", "offset_m", "height_m") if k not in names]
    if missing:
        raise SurveyFormatError(
            f"{path}: {missing[0]}: no tunnel coordinates (solve with deliver.frame: tunnel)"
        )
    xyz = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(float)
    suv = np.stack([rec["chainage_m"], rec["offset_m"], rec["height_m"]], axis=1).astype(float)
    return xyz, suv


def read_frame(folder: Path) -> TunnelFrame:
    """The tunnel frame of a result folder; SurveyFormatError naming the file and key."""
    path = Path(folder) / TUNNEL_FRAME
    try:
        doc = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise SurveyFormatError(
            f"{path}: missing (solve with deliver.frame: tunnel to get the tunnel frame)"
        ) from None
    except yaml.YAMLError as exc:
        raise SurveyFormatError(f"{path}: not valid YAML ({exc})") from None
    try:
        eTq = np.array(doc["eTq"], float)
        al = doc["alignment"]
        radius = None if al["radius_m"] is None else float(al["radius_m"])
        tf = TunnelFrame(
            eTq,
            Alignment(radius, float(al["grade"])),
            str(doc["up_source"]),
            str(doc["fit"]),
            float("nan") if doc.get("design_fit_rms_m") is None else doc["design_fit_rms_m"],
            float(doc.get("start_chainage_m", 0.0)),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise SurveyFormatError(f"{path}: {exc}: missing or malformed") from None
    if eTq.shape != (4, 4) or not np.all(np.isfinite(eTq)):
        raise SurveyFormatError(f"{path}: eTq: expected a finite 4x4 matrix")
    return tf


def _csv(header: list[str], rows: list[list[Any]]) -> str:
    buf = io.StringIO()
    buf.write(",".join(header) + "\n")
    for row in rows:
        cells = []
        for x in row:
            if isinstance(x, float):
                cells.append("" if not np.isfinite(x) else f"{x:.6g}")
            else:
                cells.append(str(x))
        buf.write(",".join(cells) + "\n")
    return buf.getvalue()


def _records_csv(records: tuple[Any, ...], columns: tuple[tuple[str, str, float], ...]) -> str:
    """CSV of dataclass records: per column (header, attribute, factor)."""
    head = [c[0] for c in columns]
    return _csv(head, [[float(getattr(r, attr)) * k for _, attr, k in columns] for r in records])


ANOMALY_COLUMNS = (
    ("chainage_m", "chainage_m", 1.0),
    ("angle_deg", "angle_deg", 1.0),
    ("amplitude_mm", "amplitude_m", 1e3),
    ("sigma_axial_m", "sigma_axial_m", 1.0),
    ("sigma_arc_m", "sigma_arc_m", 1.0),
    ("area_m2", "area_m2", 1.0),
    ("peak_mm", "peak_m", 1e3),
)
VIOLATION_COLUMNS = (
    ("chainage_from_m", "chainage_from_m", 1.0),
    ("chainage_to_m", "chainage_to_m", 1.0),
    ("angle_from_deg", "angle_from_deg", 1.0),
    ("angle_to_deg", "angle_to_deg", 1.0),
    ("max_intrusion_mm", "max_intrusion_m", 1e3),
)


def anomalies_csv(d: Deformation) -> str:
    return _records_csv(d.anomalies, ANOMALY_COLUMNS)


def violations_csv(d: Deformation) -> str:
    return _records_csv(d.violations, VIOLATION_COLUMNS)


def stations_csv(d: Deformation) -> str:
    head = ["chainage_m", "n_points"]
    for a, b in d.chords_deg:
        tag = f"{a:g}_{b:g}".replace("-", "m")
        head += [f"chord_{tag}_design_m", f"chord_{tag}_measured_m", f"convergence_{tag}_mm"]
    head += ["ovality"]
    rows = []
    for st in d.stations:
        row: list[Any] = [st.chainage_m, st.n_points]
        for k in range(len(d.chords_deg)):
            cd, cm = float(st.chord_design_m[k]), float(st.chord_measured_m[k])
            row += [cd, cm, (cm - cd) * 1e3]
        rows.append(row + [st.ovality])
    return _csv(head, rows)


def deformation_document(d: Deformation, method: str) -> dict[str, Any]:
    return {
        "method": method,
        "sign": "deviation = design - measured along the design's normal; + = inside the design",
        "threshold_mm": d.threshold_m * 1e3,
        "tolerance_mm": d.tolerance_m * 1e3,
        "noise_mm": round(d.noise_m * 1e3, 3),
        "deviation_rms_mm": round(d.deviation_rms_m * 1e3, 3),
        "deviation_p95_mm": round(d.deviation_p95_m * 1e3, 3),
        "anomalies": len(d.anomalies),
        "violations": len(d.violations),
        "stations": len(d.stations),
        "chords_deg": [list(c) for c in d.chords_deg],
    }


def write_deformation(out: Path, d: Deformation, method: str, pngs: dict[str, bytes]) -> None:
    """RESULT/deformation/ (see the module doc)."""
    folder = out / DEFORMATION
    write_text_atomic(
        folder / "deformation.yaml",
        yaml.safe_dump(deformation_document(d, method), sort_keys=False),
    )
    write_text_atomic(folder / "anomalies.csv", anomalies_csv(d))
    write_text_atomic(folder / "violations.csv", violations_csv(d))
    write_text_atomic(folder / "stations.csv", stations_csv(d))
    m = d.map
    arrays = {
        "s_edges": m.s_edges,
        "angle_edges": m.angle_edges,
        "median": m.median,
        "local": d.local,
        "background": d.background,
        "count": m.count,
        "ring_shift": d.ring_shift_m,
    }
    write_bytes_atomic(folder / "map.npz", npz_bytes(arrays))
    for name, png in pngs.items():
        write_bytes_atomic(folder / name, png)


def remove_deformation(out: Path) -> None:
    """Remove an earlier run's deformation files (they would be stale beside new poses)."""
    folder = out / DEFORMATION
    if folder.is_dir():
        for p in folder.iterdir():
            if p.is_file():
                p.unlink()
        folder.rmdir()
