"""Write and read the front-end's measurements file (`SURVEY/frontend/measurements.npz`).

Layout (documented in datasets/README.md, "Measurements"): per-frame arrays with the prefixes
`raw_` (registration on raw rays) and `stab_` (on landmark-stabilised rays), ragged cross-section
points, landmark observations and rays, travel-direction windows and telemetry priors per UAV.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ..errors import SurveyFormatError
from ..records import STATUS_CODES, DirectionWindow, FrontendResult, Measurements
from .atomic import npz_bytes, write_bytes_atomic

FOLDER = "frontend"
FILE = "measurements.npz"
SUMMARY = "summary.yaml"
_RESULT_FIELDS = (
    "qTp",
    "qTp_cov",
    "status",
    "n_obs",
    "n_inliers",
    "rms_px",
    "iterations",
    "coverage",
)


def measurement_arrays(m: Measurements) -> dict[str, np.ndarray]:
    """Flatten `Measurements` into named arrays."""
    out: dict[str, np.ndarray] = {
        "p_y": m.raw.p_y,
        "p_phi": m.raw.p_phi,
        "p_offsets": m.raw.p_offsets,
        "stab_ok": m.stab_ok,
        "stab_s_r": m.stab_s_r,
        "stab_t_r": m.stab_t_r,
        "lm_frame": m.landmarks.frame,
        "lm_id": m.landmarks.id,
        "lm_corners": m.landmarks.corners,
        "lm_time": m.landmarks.time,
        "lm_rays": m.lm_rays,
        "status_names": np.array(STATUS_CODES),
    }
    for prefix, res in (("raw", m.raw), ("stab", m.stab)):
        if res is None:
            continue
        for k in _RESULT_FIELDS:
            out[f"{prefix}_{k}"] = getattr(res, k)
        if res.qTp_dcam is not None:
            out[f"{prefix}_qTp_dcam"] = res.qTp_dcam
        if res.qTp_dqcam is not None:
            out[f"{prefix}_qTp_dqcam"] = res.qTp_dqcam
        if res.qTp_free is not None:
            out[f"{prefix}_qTp_free"] = res.qTp_free
    for variant, wins in m.directions.items():
        rows = [(w.cycle, 0 if w.side == "begin" else 1) for w in wins]
        out[f"dir_{variant}_window"] = np.array(rows, dtype=np.int32).reshape(-1, 2)
        out[f"dir_{variant}_mean"] = np.array([w.mean for w in wins]).reshape(-1, 3)
        counts = [w.d.shape[0] for w in wins]
        out[f"dir_{variant}_offsets"] = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        out[f"dir_{variant}_frames"] = np.vstack(
            [w.frames for w in wins] + [np.zeros((0, 2), np.int64)]
        )
        out[f"dir_{variant}_d"] = np.vstack([w.d for w in wins] + [np.zeros((0, 3))])
        out[f"dir_{variant}_t"] = np.vstack([w.t for w in wins] + [np.zeros((0, 3))])
        out[f"dir_{variant}_inlier"] = np.concatenate(
            [w.inlier for w in wins] + [np.zeros(0, bool)]
        )
    for uav, pr in m.telemetry.items():
        p = f"tel_{uav}_"
        out[p + "clock_offset"] = np.array(pr.clock_offset)
        out[p + "rel_T"] = pr.relative.ciTcj
        out[p + "rel_cov"] = pr.relative.cov_c
        out[p + "rel_valid"] = pr.relative.valid
        out[p + "roll"] = pr.gravity.roll
        out[p + "pitch"] = pr.gravity.pitch
        out[p + "rp_sigma"] = pr.gravity.sigma
        out[p + "rp_valid"] = pr.gravity.valid
        out[p + "height"] = pr.height.height_m
        out[p + "height_sigma"] = pr.height.sigma_m
        out[p + "height_valid"] = pr.height.valid
    return out


def summary(m: Measurements) -> dict[str, Any]:
    """Human-readable counts written beside the arrays."""

    def counts(r: FrontendResult | None) -> dict[str, int]:
        if r is None:
            return {}
        u, c = np.unique(r.status, return_counts=True)
        return {STATUS_CODES[int(k)]: int(v) for k, v in zip(u, c, strict=True)}

    def held(r: FrontendResult | None) -> int:
        return 0 if r is None else int(np.count_nonzero(r.held & r.ok))

    table1 = {}
    for variant, wins in m.directions.items():
        a = np.concatenate([w.angles for w in wins] + [np.zeros(0)])
        table1[variant] = {
            "mean_deg": float(np.degrees(a.mean())) if a.size else None,
            "std_deg": float(np.degrees(a.std())) if a.size else None,
            "n": int(a.size),
        }
    return {
        "frames": int(m.raw.status.shape[0]),
        "registration_status": {"raw": counts(m.raw), "stab": counts(m.stab)},
        # registrations that left their roll about the ring's axis free (a circular ring)
        "roll_held": {"raw": held(m.raw), "stab": held(m.stab)},
        "stabilised_fraction": float(m.stab_ok.mean()),
        "landmark_observations": int(m.landmarks.id.shape[0]),
        "direction_angle_to_mean": table1,
        "telemetry": {
            u: {
                "clock_offset_s": float(p.clock_offset),
                "clock_offset_source": m.clock_offset_source.get(u, ""),
                "relative_valid": float(p.relative.valid.mean()),
                "gaps": len(p.gaps),
            }
            for u, p in m.telemetry.items()
        },
        "seconds": {k: round(v, 2) for k, v in m.seconds.items()},
    }


def write_measurements(survey_root: str | Path, m: Measurements, config_yaml: str) -> Path:
    """Write measurements.npz, summary.yaml and the resolved config into SURVEY/frontend/.

    The old config record goes first and the new one is written last, so an interrupted write
    never leaves measurements beside a config that did not make them (`tunnelgraph run`
    trusts that record)."""
    folder = Path(survey_root) / FOLDER
    (folder / "config.resolved.yaml").unlink(missing_ok=True)
    write_bytes_atomic(folder / FILE, npz_bytes(measurement_arrays(m)))
    write_bytes_atomic(folder / SUMMARY, yaml.safe_dump(summary(m), sort_keys=False).encode())
    write_bytes_atomic(folder / "config.resolved.yaml", config_yaml.encode())
    return folder / FILE


def _result(z: dict[str, np.ndarray], prefix: str) -> FrontendResult | None:
    if f"{prefix}_qTp" not in z:
        return None
    res = FrontendResult(
        z["p_y"], z["p_phi"], z["p_offsets"], *(z[f"{prefix}_{k}"] for k in _RESULT_FIELDS)
    )
    # absent in measurements of earlier versions
    return replace(
        res,
        qTp_dcam=z.get(f"{prefix}_qTp_dcam"),
        qTp_dqcam=z.get(f"{prefix}_qTp_dqcam"),
        qTp_free=z.get(f"{prefix}_qTp_free"),
    )


def load_measurement_arrays(survey_root: str | Path, prefix: str = "") -> dict[str, np.ndarray]:
    """The arrays of SURVEY/frontend/measurements.npz (those whose name starts with `prefix`);
    SurveyFormatError when absent/corrupt."""
    path = Path(survey_root) / FOLDER / FILE
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files if k.startswith(prefix)}
    except FileNotFoundError:
        raise SurveyFormatError(
            f"{path}: no front-end measurements (run `tunnelgraph frontend`)"
        ) from None
    except Exception as exc:
        raise SurveyFormatError(f"{path}: not a readable NPZ archive ({exc})") from None


def load_results(survey_root: str | Path) -> tuple[FrontendResult, FrontendResult | None]:
    """The raw and stabilised registration results stored by `write_measurements`."""
    return results_from_arrays(load_measurement_arrays(survey_root), survey_root)


def results_from_arrays(
    z: dict[str, np.ndarray], survey_root: str | Path
) -> tuple[FrontendResult, FrontendResult | None]:
    """`load_results` on arrays already read by `load_measurement_arrays`."""
    path = Path(survey_root) / FOLDER / FILE
    raw = _result(z, "raw")
    if raw is None:
        raise SurveyFormatError(f"{path}: raw_qTp: missing array")
    stab = _result(z, "stab")
    for prefix, res in (("raw", raw), ("stab", stab)):
        for name, k, what in (("dcam", 4, "fisheye intrinsics"), ("dqcam", 1, "distortion")):
            d = None if res is None else getattr(res, f"qTp_{name}")
            if res is not None and d is not None and d.shape != (res.qTp.shape[0], 6, k):
                raise SurveyFormatError(
                    f"{path}: {prefix}_qTp_{name}: shape {d.shape}, expected "
                    f"({res.qTp.shape[0]}, 6, {k}) (frames x pose x {what})"
                )
        u = None if res is None else res.qTp_free
        if res is not None and u is not None and u.shape != (res.qTp.shape[0], 6):
            raise SurveyFormatError(
                f"{path}: {prefix}_qTp_free: shape {u.shape}, expected "
                f"({res.qTp.shape[0]}, 6) (frames x tangent direction)"
            )
    return raw, stab


def load_direction_windows(survey_root: str | Path) -> dict[str, tuple[DirectionWindow, ...]]:
    """Only the travel-direction windows per variant (reads just their arrays)."""
    z = load_measurement_arrays(survey_root, prefix="dir_")
    return {v: direction_windows(z, v) for v in ("raw", "stab") if f"dir_{v}_window" in z}


def direction_windows(z: dict[str, np.ndarray], variant: str) -> tuple[DirectionWindow, ...]:
    """Rebuild the travel-direction windows of one variant ("raw" or "stab")."""
    off = z[f"dir_{variant}_offsets"]
    out = []
    for j, (cycle, side) in enumerate(z[f"dir_{variant}_window"]):
        sl = slice(off[j], off[j + 1])
        out.append(
            DirectionWindow(
                int(cycle),
                "begin" if side == 0 else "end",
                z[f"dir_{variant}_frames"][sl],
                z[f"dir_{variant}_d"][sl],
                z[f"dir_{variant}_t"][sl],
                z[f"dir_{variant}_inlier"][sl],
                z[f"dir_{variant}_mean"][j],
            )
        )
    return tuple(out)
