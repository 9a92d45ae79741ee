"""A synthetic surveyed lining for the deliverables' tests: points on a `tunnel.Tunnel`
with noise, expressed in a camera-like frame Q_1 (y down, z along the tunnel), and section
poses along the tunnel with the measurement camera's gravity."""

from __future__ import annotations

import numpy as np

from tunnelgraph import geometry as geo
from tunnelgraph.tunnel import Alignment, Bump, Tunnel, horseshoe_points, profile_from_polyline


def horseshoe(n: int = 3600):
    return profile_from_polyline(horseshoe_points(8.8, 6.4, n), n, center=(0.0, 2.0))


def lining(
    rng: np.random.Generator,
    radius: float | None = None,
    grade: float = 0.0,
    bumps: tuple[Bump, ...] = (),
    length: float = 24.0,
    noise: float = 0.003,
    rings: int = 1200,
    per_ring: int = 400,
):
    """(tunnel, wTq, q_points, s_true, qTp, down_p): a lining sampled in `rings` rings of
    `per_ring` points between chainage 1 and length - 1, radial noise `noise` m."""
    tunnel = Tunnel(horseshoe(), Alignment(radius, grade), length, bumps)
    s = np.repeat(np.linspace(1.0, length - 1.0, rings), per_ring)
    th = rng.uniform(-np.pi, np.pi, s.size)
    w = tunnel.surface_point(s, th)
    # radial noise about the profile centre
    c = tunnel.alignment.section_to_world(s, tunnel.profile.center_u, tunnel.profile.center_v)
    d = (w - c) / np.linalg.norm(w - c, axis=1, keepdims=True)
    w = w + rng.normal(0.0, noise, s.size)[:, None] * d
    # Q_1: a camera at chainage 0.5, 2.5 m high, looking along the tunnel (z), y down,
    # slightly rolled and pitched (the registration UAV's attitude)
    wRq = (
        geo.rot_z(0.02)
        @ geo.rot_y(0.01)
        @ geo.rot_x(0.015)
        @ np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    )
    wTq = geo.make_pose(wRq, tunnel.alignment.section_to_world(0.5, 0.1, 2.5))
    qTw = geo.invert_pose(wTq)
    q = geo.transform_points(qTw, w)
    # measurement camera poses along the axis (heading of the alignment), gravity in P
    ss = np.linspace(1.0, length - 1.0, 200)
    wTp = tunnel.alignment.frame(ss)
    wTp[:, :3, 3] = tunnel.alignment.section_to_world(ss, 0.05, 3.0)
    wTp[:, :3, :3] = wTp[:, :3, :3] @ wRq  # camera axes like Q's
    qTp = np.einsum("ij,kjl->kil", qTw, wTp)
    down_p = np.einsum("kji,j->ki", wTp[:, :3, :3], np.array([0.0, 0.0, -1.0]))
    return tunnel, wTq, q, s, qTp, down_p
