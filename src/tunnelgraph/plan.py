"""Flight planning before anyone flies (issue 18 item 0): from the design profile and the
registration camera, the standoff range in which the laser ring is seen whole and registered
precisely enough, the cycle length that range allows, and where landmarks must stand to be
seen from both hover points of a hand-off.

Geometry (the hover frame): x along the tunnel axis at the hover point, y left, z up, origin
on the axis at invert level below the registration camera's hover point; the camera at height
`camera_height_m`, `camera_lateral_m` left of the axis, looking along +x and pitched up by
`pitch_deg`; the ring at distance s ahead is the design profile at chainage s, turned with the
alignment's heading on a horizontal curve and lifted by its grade (`to_hover`).

1. **Seen whole**: the nearest standoff `s_min` at which every point of the ring projects
   inside the image, `margin_px` in from its edges (the ring only shrinks as it recedes).
2. **Registered precisely enough**: the 2D-3D registration's depth error at standoff s,
   to first order: the ring's image radius r = f R / s moves by f R / s² per metre, and N
   centres of noise σ_px fix the mean radius to σ_px / √N; a relative focal error ε of the
   camera's calibration scales the depth by ε:  σ_s(s)² = (σ_px s² / (f R √N))² + (ε s)²,
   with R the ring's RMS radius about its centre. `s_max` is where σ_s reaches the user's
   tolerance `depth_sigma_m`.
3. **Cycle length**: the ring recedes from the start standoff over a cycle, so
   L = s_max − s_start with s_start = s_min, shortened until a landmark is seen from both
   hover points of a hand-off (4.).
4. **Landmarks**: a marker of side a on the lining at polar angle φ, `ahead` metres beyond the
   next hover point, is seen from this hover point (distance L + ahead) and the next (ahead)
   when it projects inside the image with a side of at least `min_side_px` from both; the
   plan gives, per angle, the range of `ahead` where that holds. Not modelled: the lining
   hiding the far inner wall on a tight curve (the simulator does test the line of sight).

Every input is what a user knows before flying: the design profile, the camera (as calibrated,
with the calibration's focal σ), the heights they will fly, their laser-centre noise and their
accuracy tolerance.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .cameras import PinholeCamera, pinhole_focal_for_hfov
from .config import SimulationConfig
from .tunnel import Profile

Array = NDArray[np.float64]


@dataclass(frozen=True)
class PlanInputs:
    """What the plan needs (see the module docstring): the profile; the registration camera,
    its pitch (deg, up) and hover position (m); the number of laser centres per ring and their
    noise (px); the camera calibration's relative focal σ; the depth tolerance (m); the
    landmarks' side (m), polar angles (deg) and smallest decodable side (px); the image margin
    (px); the slack (m of `ahead`) a landmark's placement needs; the alignment's horizontal
    radius (m, positive turning left, None straight) and grade (rise per metre)."""

    profile: Profile
    camera: PinholeCamera
    pitch_deg: float
    camera_height_m: float
    camera_lateral_m: float = 0.0
    points_per_ring: int = 720
    pixel_noise_px: float = 0.5
    focal_rel_sigma: float = 5e-4
    depth_sigma_m: float = 0.01
    marker_side_m: float = 0.4
    marker_angles_deg: tuple[float, ...] = tuple(range(-180, 180, 15))
    min_side_px: float = 20.0
    margin_px: float = 10.0
    zone_width_m: float = 1.0
    radius_m: float | None = None
    grade: float = 0.0


@dataclass(frozen=True)
class LandmarkZone:
    """Where a landmark at polar angle `angle_deg` is seen from both hover points: `ahead`
    (m beyond the next hover point) from `ahead_min_m` to `ahead_max_m`; NaN when nowhere."""

    angle_deg: float
    ahead_min_m: float
    ahead_max_m: float


@dataclass(frozen=True)
class FlightPlan:
    """The plan: the standoff range (m), the cycle length (m), the depth σ (m) at both ends of
    the range, the landmark zones, and the warnings (a plan that cannot be flown)."""

    standoff_min_m: float
    standoff_max_m: float
    cycle_length_m: float
    depth_sigma_at_min_m: float
    depth_sigma_at_max_m: float
    landmarks: tuple[LandmarkZone, ...]
    warnings: tuple[str, ...]


def camera_rotation(pitch_deg: float) -> Array:
    """hTc: the registration camera's axes (OpenCV: x right, y down, z forward) in the hover
    frame (x forward, y left, z up), pitched up by `pitch_deg`."""
    p = np.deg2rad(pitch_deg)
    z = np.array([np.cos(p), 0.0, np.sin(p)])
    x = np.array([0.0, -1.0, 0.0])
    return np.column_stack([x, np.cross(z, x), z])


def to_hover(inputs: PlanInputs, s: Array, u: Array, v: Array) -> Array:
    """Hover-frame points (N, 3) of section coordinates: chainage s (m) ahead of the hover
    point along the alignment, lateral u (m, left) and height v (m) in that section; on a curve
    the section turns with the alignment's heading, a grade lifts it by grade * s."""
    s, u, v = (np.asarray(x, float) for x in np.broadcast_arrays(s, u, v))
    if inputs.radius_m is None:
        x, y, yaw = s, np.zeros_like(s), np.zeros_like(s)
    else:
        yaw = s / inputs.radius_m
        x, y = inputs.radius_m * np.sin(yaw), inputs.radius_m * (1.0 - np.cos(yaw))
    return np.stack([x - u * np.sin(yaw), y + u * np.cos(yaw), v + inputs.grade * s], axis=-1)


def ring_points(inputs: PlanInputs, s: float) -> Array:
    """The ring at standoff s (m) in the camera frame (N, 3)."""
    uv = inputs.profile.polyline()[:: max(1, inputs.profile.n // 720)]
    h = to_hover(inputs, np.full(len(uv), s), uv[:, 0], uv[:, 1])
    eye = np.array([0.0, inputs.camera_lateral_m, inputs.camera_height_m])
    return (h - eye) @ camera_rotation(inputs.pitch_deg)


def ring_inside(inputs: PlanInputs, s: float) -> bool:
    """True when the whole ring at standoff s projects inside the image, margin_px in."""
    cam = inputs.camera
    uv, ok = cam.project(ring_points(inputs, s))
    m = inputs.margin_px
    ok &= (uv[:, 0] >= m) & (uv[:, 0] <= cam.width - 1 - m)
    ok &= (uv[:, 1] >= m) & (uv[:, 1] <= cam.height - 1 - m)
    return bool(ok.all())


def depth_sigma(inputs: PlanInputs, s: float) -> float:
    """The first-order depth σ (m) of the registration at standoff s (module docstring)."""
    uv = inputs.profile.polyline()
    centre = uv.mean(axis=0)
    r_rms = float(np.sqrt(np.mean(np.sum((uv - centre) ** 2, axis=1))))
    f = np.sqrt(inputs.camera.fx * inputs.camera.fy)
    noise = inputs.pixel_noise_px * s**2 / (f * r_rms * np.sqrt(inputs.points_per_ring))
    return float(np.hypot(noise, inputs.focal_rel_sigma * s))


def _bisect(pred, lo: float, hi: float, iters: int = 60) -> float:
    """The boundary between pred False at lo and pred True at hi."""
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if pred(mid) else (mid, hi)
    return hi


def marker_corners(inputs: PlanInputs, angle_deg: float, s: Array) -> Array:
    """Hover-frame corners (N, 4, 3) of a square marker flat on the design lining at polar
    angle `angle_deg` and chainages `s` (N,) ahead of the hover point: one edge along the
    profile (its tangent), the other perpendicular to it in the lining's surface, which a
    grade tilts and a curve turns (as `Tunnel.surface_frame` places the simulator's markers;
    the tangents by central differences)."""
    prof = inputs.profile
    s = np.asarray(s, float)

    def point(ss: Array, th: float) -> Array:
        rho = float(prof.radius(th))
        u = prof.center_u + rho * np.cos(th)
        v = prof.center_v + rho * np.sin(th)
        return to_hover(inputs, ss, np.full(ss.shape, u), np.full(ss.shape, v))

    th, eps = np.deg2rad(angle_deg), 2.0 * np.pi / prof.n  # the simulator's step
    p = point(s, th)
    ys = point(s, th + eps) - point(s, th - eps)  # along the profile
    xs = point(s + eps, th) - point(s - eps, th)  # along the tunnel, in the surface
    y = ys / np.linalg.norm(ys, axis=1, keepdims=True)
    n = np.cross(ys, xs)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    centre = to_hover(inputs, s, np.full(s.shape, prof.center_u), np.full(s.shape, prof.center_v))
    n *= np.where(np.sum(n * (centre - p), axis=1) < 0, -1.0, 1.0)[:, None]  # into the tunnel
    x = np.cross(y, n)
    a = 0.5 * inputs.marker_side_m
    signs = np.array([[-1.0, 1.0], [1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]])
    return p[:, None, :] + a * (signs[None, :, :1] * x[:, None] + signs[None, :, 1:] * y[:, None])


def landmark_zone(inputs: PlanInputs, angle_deg: float, cycle_m: float) -> LandmarkZone:
    """`LandmarkZone` of one polar angle for cycles of `cycle_m` (`ahead` scanned every 5 cm
    from 0.5 m to 60 m); the marker as `marker_corners` places it."""
    eye = np.array([0.0, inputs.camera_lateral_m, inputs.camera_height_m])
    hTc = camera_rotation(inputs.pitch_deg)
    aheads = np.arange(0.5, 60.0, 0.05)
    ok = np.ones(len(aheads), bool)
    for extra in (0.0, cycle_m):  # seen from the next hover point and from this one
        pts = marker_corners(inputs, angle_deg, aheads + extra).reshape(-1, 3)
        uv, inside = inputs.camera.project((pts - eye) @ hTc)
        uv, inside = uv.reshape(-1, 4, 2), inside.reshape(-1, 4)
        side = np.linalg.norm(uv - np.roll(uv, 1, axis=1), axis=2).min(axis=1)
        ok &= inside.all(axis=1) & (side >= inputs.min_side_px)
    good = aheads[ok]
    if not len(good):
        return LandmarkZone(float(angle_deg), float("nan"), float("nan"))
    return LandmarkZone(float(angle_deg), float(good.min()), float(good.max()))


def ring_fraction(inputs: PlanInputs, s: float) -> float:
    """The fraction of the ring's length at standoff s that projects inside the image."""
    cam = inputs.camera
    pts = ring_points(inputs, s)
    uv, ok = cam.project(pts)
    m = inputs.margin_px
    ok &= (uv[:, 0] >= m) & (uv[:, 0] <= cam.width - 1 - m)
    ok &= (uv[:, 1] >= m) & (uv[:, 1] <= cam.height - 1 - m)
    seg = np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1)
    return float(np.sum(seg * ok) / np.sum(seg))


def plan_flight(inputs: PlanInputs) -> FlightPlan:
    """The flight plan (module docstring). The cycle is the depth-limited span, shortened (by
    bisection, to 1 cm) until a landmark at one of `marker_angles_deg` is seen from both hover
    points over `zone_width_m` of placement;
    warnings when no standoff sees the ring whole, when the depth tolerance is already exceeded
    where the ring first fits, or when no cycle length lets both hover points see a landmark."""
    warns: list[str] = []
    far = 200.0
    nan = float("nan")
    if not ring_inside(inputs, far):
        msg = (
            "the ring never fits the registration camera's image (check its pitch, height and "
            "field of view against the profile)"
        )
        return FlightPlan(nan, nan, nan, nan, nan, (), (msg,))
    s_min = _bisect(lambda s: ring_inside(inputs, s), 0.3, far)
    if depth_sigma(inputs, s_min) > inputs.depth_sigma_m:
        warns.append(
            f"where the ring first fits the image ({s_min:.1f} m) the registration's depth σ is "
            f"{1e3 * depth_sigma(inputs, s_min):.1f} mm, above the tolerance "
            f"{1e3 * inputs.depth_sigma_m:.1f} mm: a wider lens or a better calibration"
        )
        s_max = s_min
    else:
        s_max = _bisect(lambda s: depth_sigma(inputs, s) > inputs.depth_sigma_m, s_min, 1e4)

    def holds(c: float) -> bool:  # a landmark zone at least zone_width_m wide at cycle c
        zs = [landmark_zone(inputs, a, c) for a in inputs.marker_angles_deg]
        return any(z.ahead_max_m - z.ahead_min_m >= inputs.zone_width_m for z in zs)

    cycle = s_max - s_min
    if not holds(cycle):
        if holds(0.05):  # the zone narrows as the cycle grows: bisect to 1 cm
            lo, hi = 0.05, cycle
            while hi - lo > 0.01:
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if holds(mid) else (lo, mid)
            cycle = lo
        else:
            cycle = 0.0
            warns.append(
                "no cycle length lets both hover points see a landmark at the given angles "
                "(larger markers, other angles)"
            )
    zones = tuple(landmark_zone(inputs, a, cycle) for a in inputs.marker_angles_deg)
    return FlightPlan(
        standoff_min_m=s_min,
        standoff_max_m=s_min + cycle,
        cycle_length_m=cycle,
        depth_sigma_at_min_m=depth_sigma(inputs, s_min),
        depth_sigma_at_max_m=depth_sigma(inputs, s_min + cycle),
        landmarks=zones,
        warnings=tuple(warns),
    )


def check_flight(
    inputs: PlanInputs,
    standoff_m: float,
    cycle_length_m: float,
    landmarks: tuple[tuple[float, float], ...],
) -> list[str]:
    """Warnings for a configured flight against the plan: a start standoff where the ring is
    not seen whole (with the fraction that is), a ring receding past the depth tolerance
    within a cycle, landmarks (polar angle deg, ahead m) not seen from both hover points of a
    hand-off of cycles of `cycle_length_m`."""
    out = []
    if not ring_inside(inputs, standoff_m):
        whole = (
            f"; it is seen whole from {_bisect(lambda s: ring_inside(inputs, s), 0.3, 200.0):.1f} m"
            if ring_inside(inputs, 200.0)
            else "; it is never seen whole"
        )
        out.append(
            f"standoff {standoff_m:.1f} m: {100 * ring_fraction(inputs, standoff_m):.0f} % of "
            f"the ring is in the registration image{whole}"
        )
    end = standoff_m + cycle_length_m
    if depth_sigma(inputs, end) > inputs.depth_sigma_m:
        out.append(
            f"the ring recedes to {end:.1f} m within a cycle, where the registration's depth σ "
            f"is {1e3 * depth_sigma(inputs, end):.1f} mm, above the tolerance "
            f"{1e3 * inputs.depth_sigma_m:.1f} mm: shorter cycles"
        )
    for angle, ahead in landmarks:
        zone = landmark_zone(inputs, angle, cycle_length_m)
        if not (zone.ahead_min_m <= ahead <= zone.ahead_max_m):
            where = (
                f"{zone.ahead_min_m:.1f}-{zone.ahead_max_m:.1f} m"
                if np.isfinite(zone.ahead_min_m)
                else "nowhere"
            )
            out.append(
                f"a landmark at {angle:.0f} deg, {ahead:.1f} m ahead of a hover point, is not "
                f"seen from both hover points of a {cycle_length_m:.1f} m cycle (at that angle: "
                f"{where})"
            )
    return out


def inputs_from_config(
    sim: SimulationConfig,
    depth_sigma_m: float = 0.01,
    focal_rel_sigma: float = 5e-4,
) -> PlanInputs:
    """The plan's inputs from a config's `simulation` section, which states the design profile,
    the registration camera, the heights flown and the landmarks; the depth tolerance (m) and
    the calibration's relative focal σ are the user's."""
    from .tunnel import design_profile

    p = sim.tunnel.profile
    prof = design_profile(p.kind, p.width, p.height, p.diameter, p.path, p.samples)
    r = sim.registration_camera
    f = r.fx or pinhole_focal_for_hfov(r.width, r.hfov_deg)
    cam = PinholeCamera(r.width, r.height, f, f, (r.width - 1) / 2, (r.height - 1) / 2, r.dist)
    return PlanInputs(
        profile=prof,
        camera=cam,
        pitch_deg=r.pitch_deg,
        camera_height_m=sim.flight.registration.height_m,
        camera_lateral_m=sim.flight.registration.lateral_m,
        points_per_ring=sim.laser.points_per_ring,
        pixel_noise_px=r.pixel_noise_px,
        focal_rel_sigma=focal_rel_sigma,
        depth_sigma_m=depth_sigma_m,
        marker_side_m=sim.landmarks.size_m,
        marker_angles_deg=tuple(sim.landmarks.angles_deg),
        min_side_px=sim.landmarks.min_side_px,
        radius_m=sim.tunnel.alignment.radius,
        grade=sim.tunnel.alignment.grade,
    )


def configured_flight_warnings(sim: SimulationConfig, inputs: PlanInputs) -> list[str]:
    """`check_flight` of the config's own flight (standoff, cycle length, landmarks)."""
    fl = sim.flight
    marks = tuple((float(a), float(sim.landmarks.ahead_m)) for a in sim.landmarks.angles_deg)
    return check_flight(inputs, fl.registration.standoff_m, fl.cycle_length_m, marks)


def zones_around(inputs: PlanInputs, cycle_m: float, step_deg: float = 15.0) -> list[LandmarkZone]:
    """Landmark zones at every `step_deg` of polar angle (those with a place only), for
    choosing where markers go on a profile or a curve."""
    zones = [landmark_zone(inputs, a, cycle_m) for a in np.arange(-180.0, 180.0, step_deg)]
    return [z for z in zones if np.isfinite(z.ahead_min_m)]


def plan_document(plan: FlightPlan, inputs: PlanInputs, configured: list[str]) -> dict:
    """The flight-plan file's content (YAML-ready), with the zones at every 15 deg of polar
    angle for the plan's cycle (`zones_around`)."""
    around = zones_around(inputs, plan.cycle_length_m) if plan.cycle_length_m > 0 else []
    return {
        "flight_plan": {
            "registration_standoff_m": {
                "min": round(plan.standoff_min_m, 3),
                "max": round(plan.standoff_max_m, 3),
            },
            "cycle_length_m": round(plan.cycle_length_m, 3),
            "depth_sigma_mm": {
                "at_min": round(1e3 * plan.depth_sigma_at_min_m, 3),
                "at_max": round(1e3 * plan.depth_sigma_at_max_m, 3),
            },
            "landmarks": [
                {
                    "angle_deg": z.angle_deg,
                    "ahead_m": None
                    if not np.isfinite(z.ahead_min_m)
                    else [round(z.ahead_min_m, 2), round(z.ahead_max_m, 2)],
                }
                for z in plan.landmarks
            ],
            "warnings": list(plan.warnings),
            "landmark_places_all_angles": [
                {
                    "angle_deg": float(z.angle_deg),
                    "ahead_m": [round(z.ahead_min_m, 2), round(z.ahead_max_m, 2)],
                }
                for z in around
            ],
        },
        "assumptions": {
            "depth_sigma_tolerance_mm": 1e3 * inputs.depth_sigma_m,
            "focal_rel_sigma": inputs.focal_rel_sigma,
            "pixel_noise_px": inputs.pixel_noise_px,
            "points_per_ring": inputs.points_per_ring,
            "marker_side_m": inputs.marker_side_m,
            "min_side_px": inputs.min_side_px,
            "camera_height_m": inputs.camera_height_m,
            "pitch_deg": inputs.pitch_deg,
        },
        "configured_flight_warnings": configured,
    }


AUTO_KEYS: tuple[tuple[str, ...], ...] = (
    ("flight", "registration", "standoff_m"),
    ("flight", "cycle_length_m"),
    ("landmarks", "angles_deg"),
    ("landmarks", "ahead_m"),
)
# the sections of a `simulation` mapping the plan reads (`inputs_from_config`)
PLAN_SECTIONS = ("tunnel", "registration_camera", "laser", "landmarks", "flight")
# where landmarks may stand when the plan chooses: the walls, within 30 deg of the profile
# centre's horizontal (the invert is driven over, the crown is out of reach)
WALL_ANGLES_DEG: tuple[float, ...] = (
    -30.0,
    -15.0,
    0.0,
    15.0,
    30.0,
    150.0,
    165.0,
    180.0,
    195.0,
    210.0,
)


def landmark_angles(inputs: PlanInputs, cycle_m: float) -> tuple[float, float] | None:
    """Two wall angles (WALL_ANGLES_DEG) for the landmarks of cycles of `cycle_m`: among the
    pairs whose places seen from both hover points overlap by at least `zone_width_m`, the
    pair farthest apart around the ring (the stabilization's scale comes from the distance
    between the two landmarks' rays), then the widest overlap; None when no pair overlaps."""
    zones = {a: landmark_zone(inputs, a, cycle_m) for a in WALL_ANGLES_DEG}
    best: tuple[float, float, tuple[float, float]] | None = None
    for i, a in enumerate(WALL_ANGLES_DEG):
        for b in WALL_ANGLES_DEG[i + 1 :]:
            za, zb = zones[a], zones[b]
            if not (np.isfinite(za.ahead_min_m) and np.isfinite(zb.ahead_min_m)):
                continue  # no place at one of them
            common = min(za.ahead_max_m, zb.ahead_max_m) - max(za.ahead_min_m, zb.ahead_min_m)
            if common < inputs.zone_width_m:
                continue
            sep = abs((b - a + 180.0) % 360.0 - 180.0)
            key = (sep, common, (a, b))
            if best is None or key[:2] > best[:2]:
                best = key
    return None if best is None else best[2]


def _parent(data: Any, path: tuple[str, ...], create: bool = False) -> Any:
    """The mapping holding `path`'s last key in a raw mapping (made when `create`), or a
    non-mapping when a section on the way is not one."""
    d = data
    for k in path[:-1]:
        if not isinstance(d, dict):
            return None
        d = d.setdefault(k, {}) if create else d.get(k, {})
    return d


def _planned_paths(data: dict) -> list[tuple[str, ...]]:  # type: ignore[type-arg]
    """The AUTO_KEYS a raw `simulation` mapping leaves to the plan: absent or `auto`."""
    out = []
    for path in AUTO_KEYS:
        d = _parent(data, path)
        if isinstance(d, dict) and d.get(path[-1], "auto") == "auto":
            out.append(path)
    return out


_PLANNED: dict[str, dict[tuple[str, ...], Any]] = {}


def planned_flight(data: dict) -> dict:  # type: ignore[type-arg]
    """A raw `simulation` mapping with every AUTO_KEYS entry that is absent or `auto` filled
    with the plan's value (the simulator's default flight is the plan's, issue 18 item 0):
    - the standoff where the ring is first seen whole (rounded up to 0.1 m);
    - the longest cycle the depth tolerance and the landmarks allow from that standoff
      (rounded down to 0.1 m);
    - two wall angles for the landmarks (`landmark_angles`);
    - the landmarks' `ahead` in the middle of the places every angle is seen from both hover
      points (0.1 m).
    Numbers given stay. Raises ValueError when the plan has no such flight. The plan depends
    on PLAN_SECTIONS only and is cached on them."""
    import copy
    import json

    from pydantic import ValidationError

    auto = _planned_paths(data)
    if not auto:
        return data
    key = json.dumps({k: data.get(k) for k in PLAN_SECTIONS}, sort_keys=True, default=str)
    if key not in _PLANNED:
        from .errors import TunnelgraphError

        raw = copy.deepcopy(data)
        for path in auto:  # placeholders: the fields' defaults (not used by the plan)
            d = _parent(raw, path)
            if isinstance(d, dict):
                d.pop(path[-1], None)
        try:
            sim = SimulationConfig.model_validate(raw, context={"planning": True})
        except ValidationError:
            return data  # the config is invalid anyway: its own validation says where
        try:
            _PLANNED[key] = _plan_values(sim, auto)
        except TunnelgraphError as exc:  # the profile file (the plan reads it)
            raise ValueError(f"tunnel.profile.path: {exc}") from None
    out = copy.deepcopy(data)
    for path, value in _PLANNED[key].items():
        _parent(out, path, create=True)[path[-1]] = copy.deepcopy(value)
    return out


def _plan_values(sim: SimulationConfig, auto: list[tuple[str, ...]]) -> dict[tuple[str, ...], Any]:
    """The planned value of each of `auto` for a config (see `planned_flight`)."""
    inputs = inputs_from_config(sim)
    plan = plan_flight(inputs)
    named = ", ".join(".".join(p) for p in auto)
    if not np.isfinite(plan.standoff_min_m) or plan.cycle_length_m <= 0.1:
        why = "; ".join(plan.warnings) or "no cycle fits"
        raise ValueError(
            f"flight ({named} from `tunnelgraph plan`): the plan finds no flight ({why}); "
            "give these keys numbers"
        )
    fl = sim.flight
    standoff = fl.registration.standoff_m
    if ("flight", "registration", "standoff_m") in auto:
        standoff = np.ceil(plan.standoff_min_m * 10 - 1e-9) / 10
    cycle = fl.cycle_length_m
    if ("flight", "cycle_length_m") in auto:
        cycle = np.floor(min(plan.cycle_length_m, plan.standoff_max_m - standoff) * 10) / 10
        if cycle < 0.1:
            raise ValueError(
                f"flight.cycle_length_m from `tunnelgraph plan`: a standoff of {standoff:.1f} m "
                f"leaves no cycle within the plan's range {plan.standoff_min_m:.1f}-"
                f"{plan.standoff_max_m:.1f} m"
            )
    angles = [float(a) for a in sim.landmarks.angles_deg]
    if ("landmarks", "angles_deg") in auto:
        pair = landmark_angles(inputs, cycle)
        if pair is None:
            raise ValueError(
                "landmarks.angles_deg from `tunnelgraph plan`: no two wall angles are seen from "
                f"both hover points of {cycle:.1f} m cycles (larger markers, or give the angles)"
            )
        angles = [float(a) for a in pair]
    ahead = sim.landmarks.ahead_m
    if ("landmarks", "ahead_m") in auto:
        zones = [landmark_zone(inputs, a, cycle) for a in angles]
        lo = max(z.ahead_min_m for z in zones)
        hi = min(z.ahead_max_m for z in zones)
        if not (all(np.isfinite(z.ahead_min_m) for z in zones) and lo <= hi):
            raise ValueError(
                "landmarks.ahead_m from `tunnelgraph plan`: no place is seen from both hover "
                f"points at every angle of landmarks.angles_deg {angles} with {cycle:.1f} m cycles"
            )
        ahead = round(0.5 * (lo + hi), 1)
    values: dict[tuple[str, ...], Any] = {
        ("flight", "registration", "standoff_m"): float(standoff),
        ("flight", "cycle_length_m"): float(cycle),
        ("landmarks", "angles_deg"): angles,
        ("landmarks", "ahead_m"): float(ahead),
    }
    return {p: values[p] for p in auto}
