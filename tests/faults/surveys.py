"""Degenerate and damaged copies of the committed sample survey (for the fault suite)."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np

from tunnelgraph.io.survey import load_survey, load_truth, write_survey
from tunnelgraph.records import CycleInfo, Frames

from conftest import SAMPLE


def copy_sample(dst: Path) -> Path:
    shutil.copytree(SAMPLE, dst)
    return dst


def _cut_frames(f: Frames, n: int) -> Frames:
    q, p = int(f.q_offsets[n]), int(f.p_offsets[n])
    keep = f.lm_frame < n
    return dataclasses.replace(
        f,
        time=f.time[:n],
        cycle=f.cycle[:n],
        section=f.section[:n],
        handoff=f.handoff[:n],
        laser_on=f.laser_on[:n],
        q_px=f.q_px[:q],
        q_offsets=f.q_offsets[: n + 1],
        p_px=f.p_px[:p],
        p_offsets=f.p_offsets[: n + 1],
        lm_frame=f.lm_frame[keep],
        lm_id=f.lm_id[keep],
        lm_corners=f.lm_corners[keep],
        p_points=None if f.p_points is None else f.p_points[:p],
    )


def cut_sample(dst: Path, n: int, blank_registration: bool = False) -> Path:
    """The sample survey's first `n` frames (cycles cut to match, ground truth kept); with
    `blank_registration`, no registration-camera laser pixel in any frame."""
    s = load_survey(SAMPLE)
    truth = load_truth(SAMPLE)
    f = _cut_frames(s.frames, n)
    if blank_registration:
        f = dataclasses.replace(
            f, q_px=np.zeros((0, 2), np.float32), q_offsets=np.zeros(n + 1, np.int64)
        )
    cycles = []
    for c in s.cycles:
        if c.first_frame >= n:
            break
        hf, hl = (c.handoff_first, min(c.handoff_last, n - 1))
        cycles.append(CycleInfo(c.index, c.first_frame, min(c.last_frame, n - 1), hf, hl))
    truth = dataclasses.replace(truth, wTp=truth.wTp[:n], wTq=truth.wTq[:n])
    survey = dataclasses.replace(s, frames=f, cycles=tuple(cycles))
    tel = {
        Path(v).relative_to(SAMPLE).as_posix(): Path(v).read_bytes() for v in s.telemetry.values()
    }
    write_survey(dst, survey, truth, extra_files=tel)
    return dst
