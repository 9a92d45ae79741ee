"""The measurement fisheye's calibration relinearised by outer front-end passes
(`solve.graph.calibration.relinearize`).

The graph estimates the fisheye's intrinsics correction c (`cameras.FISHEYE_PARAMETERS`)
through each registration's first-order sensitivity to it, computed by the front-end about the
survey's camera. On rays that graze the lining (the ring's far parts, up to ~87 deg off-axis)
the triangulated radius is far from linear in the intrinsics, and the first-order step
overshoots (measured on the Maoliling profile's tuning seed 9: 1.4-2.8x, alternating in sign).

Pass 0 is the ordinary solve. Pass k >= 1 re-runs the front-end's light-section and
registrations through the survey's camera moved by the linearisation point l_k
(`cameras.fisheye_with`), l_k = l_(k-1) + damping c_(k-1) (`cameras.compose_fisheye`), and
solves the graph again, its fisheye prior still on the total correction l_k + c (mean
l_k^-1 on this pass's c). The passes stop when a pass's correction is below `tolerance` of its
sigma, or after `passes`. The result is the last pass's solution with its correction composed
onto l_k and its sections expressed in the survey's own camera, so everything downstream (the
sections' re-triangulation, the metrics, solution.yaml) reads it as it reads a plain solve.

The loop (`relinearize`) is pure: the caller gives it `run_pass(l) -> (input, solution)`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .cameras import FisheyeCamera, compose_fisheye, fisheye_with
from .config import RelinearizeConfig
from .records import FISHEYE_KEYS, Calibration, FrontendResult, Solution, SolveInput

log = logging.getLogger(__name__)

Array = NDArray[np.float64]
RunPass = Callable[[Array], tuple[SolveInput, Solution]]


@dataclass(frozen=True)
class Pass:
    """One pass: the camera's linearisation point l (the survey's camera corrected by it ran
    the front-end), the graph's correction c relative to it, c's sigma, and the seconds the
    pass took (front-end and graph; 0 for pass 0, the ordinary solve)."""

    linearization: Array  # (4,)
    correction: Array  # (4,)
    sigma: Array  # (4,)
    seconds: float

    @property
    def step_sigmas(self) -> float:
        """The largest component of the correction in its sigmas."""
        return float(np.max(np.abs(self.correction) / self.sigma))

    def to_dict(self) -> dict[str, Any]:
        def named(x: Array) -> dict[str, float]:
            return {k: float(v) for k, v in zip(FISHEYE_KEYS, x, strict=True)}

        return {
            "linearization": named(self.linearization),
            "correction": named(self.correction),
            "total": named(compose_fisheye(self.linearization, self.correction)),
            "step_sigmas": round(self.step_sigmas, 4),
            "seconds": round(self.seconds, 2),
        }


def fisheye_of(sol: Solution) -> Array:
    """A solution's fisheye correction (4,); zeros without a calibration."""
    return np.asarray(sol.calibration.fisheye if sol.calibration else np.zeros(4), float)


def correction_sigma(sol: Solution, prior: tuple[float, float, float, float]) -> Array:
    """The sigma of a solution's fisheye correction: the calibration stage's marginal
    (solution info `calibration_sigma`), the `prior`'s where there is none."""
    cs = sol.info.get("calibration_sigma")
    fc = cs.get("fisheye_correction") if isinstance(cs, dict) else None
    sig = np.array([fc[k] for k in FISHEYE_KEYS], float) if isinstance(fc, dict) else None
    if sig is None or not np.all(np.isfinite(sig) & (sig > 0)):
        return np.asarray(prior, float)
    return sig


def relinearize(
    data: SolveInput,
    sol: Solution,
    run_pass: RunPass,
    cfg: RelinearizeConfig,
    prior_sigmas: tuple[float, float, float, float],
) -> tuple[SolveInput, Solution, list[Pass]]:
    """The passes after the ordinary solve (`data`, `sol`; module doc). Returns the last
    pass's input and solution (its correction relative to its linearisation point) and every
    pass; `finish` turns them into the survey camera's terms."""
    lin = np.zeros(4)
    passes = [Pass(lin, fisheye_of(sol), correction_sigma(sol, prior_sigmas), 0.0)]
    for k in range(1, cfg.passes + 1):
        if converged(passes, cfg):
            break
        lin = compose_fisheye(lin, cfg.damping * passes[-1].correction)
        t0 = time.perf_counter()
        data, sol = run_pass(lin)
        c = fisheye_of(sol)
        passes.append(Pass(lin, c, correction_sigma(sol, prior_sigmas), time.perf_counter() - t0))
        log.info(
            "relinearised pass %d: fisheye focal %+.4f %%, correction %.2f sigma (%.0f s)",
            k,
            100 * compose_fisheye(lin, c)[0],
            passes[-1].step_sigmas,
            passes[-1].seconds,
        )
    return data, sol, passes


def converged(passes: list[Pass], cfg: RelinearizeConfig) -> bool:
    """Whether the last pass's correction is below the tolerance."""
    return passes[-1].step_sigmas < cfg.tolerance


def finish(
    data: SolveInput,
    sol: Solution,
    passes: list[Pass],
    camera: FisheyeCamera,
    cfg: RelinearizeConfig,
    original: SolveInput,
) -> tuple[SolveInput, Solution]:
    """The last pass in the survey camera's terms: its sections re-triangulated from the
    pass's camera back to the survey's `camera` (the pixels they came from, the same laser
    plane), no prior offset, the fisheye markers of the `original` input, and the
    solution's fisheye correction composed onto the pass's linearisation point (its pulls,
    taken against the pass's prior mean, are already those of the total to first order).
    Solution info `relinearization` records every pass."""
    from .backend.graph.solve import retriangulated

    last = passes[-1]
    if len(passes) > 1 and not converged(passes, cfg):
        log.info(
            "relinearised passes: the last pass's fisheye correction is still %.1f sigma "
            "(tolerance %.2f) after %d pass(es): not converged",
            last.step_sigmas,
            cfg.tolerance,
            len(passes) - 1,
        )
    record = {
        "passes": [p.to_dict() for p in passes],
        "converged": converged(passes, cfg),
        "seconds": round(sum(p.seconds for p in passes), 2),  # front-end and graph, all passes
    }
    if len(passes) == 1 or sol.calibration is None:
        return data, replace(sol, info={**sol.info, "relinearization": record})
    pass_camera = fisheye_with(camera, last.linearization)
    laser = data.laser
    assert laser is not None

    def back(res: FrontendResult | None) -> FrontendResult | None:
        if res is None:
            return None
        p = retriangulated(res.p_y.astype(float), pass_camera, camera, laser)
        return replace(res, p_y=p.astype(res.p_y.dtype))

    raw = back(data.raw)
    assert raw is not None
    out = replace(
        data,
        raw=raw,
        stab=back(data.stab),
        camera=camera,
        fisheye_prior=None,
        fisheye_markers=original.fisheye_markers,
    )
    total = compose_fisheye(last.linearization, last.correction)
    cal: Calibration = replace(sol.calibration, fisheye=tuple(float(x) for x in total))  # type: ignore[arg-type]
    return out, replace(sol, calibration=cal, info={**sol.info, "relinearization": record})
