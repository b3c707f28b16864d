"""Random street layouts: the road, what stands beside it, side streets, street ends and traffic.

`build_scene(rng, lidar)` draws one scene. Street frame: u along the street, w across (w = 0 the
centre line, left positive), metres. Each part below adds its primitives to the `Scene` in a
fixed order; the generator's draws follow that order, so a seed always gives the same scene.
"""

from __future__ import annotations

import math

import numpy as np

from lidarup_jax.data.synthetic.lidar import Lidar
from lidarup_jax.data.synthetic.materials import BUILDING, EGO, FENCE, FOLIAGE, METAL, POLE, SIDEWALK, SIGN, WALL
from lidarup_jax.data.synthetic.scene import (
    Scene,
    add_building_row,
    add_bush,
    add_car,
    add_person,
    add_tree,
    object_albedo,
)

_FAR = 90.0  # the street is furnished for |u| < _FAR [m]
_STYLES = ("urban", "residential", "suburban", "rural")


def _free(sc: Scene, u, w, half_len=3.0, half_wid=1.4) -> bool:
    """Outside the ego vehicle (about 4.5 m x 1.8 m around the sensor)."""
    return abs(u) > 2.6 + half_len or abs(w - sc.w_v) > 1.0 + half_wid


def _overlaps(a0, a1, spans) -> bool:
    return any(a < a1 and a0 < b for a, b in spans)


def _street(rng: np.random.Generator, lidar: Lidar) -> tuple[Scene, list[float]]:
    """The scene with its road: style, cross-section (lanes, parking lanes), surface, ego car.

    Returns the scene and the parking-lane / shoulder width [m] of the left and right side.
    """
    height = lidar.mount_height_m + rng.normal(0.0, 0.04)
    sc = Scene(rng, height)
    style = str(rng.choice(list(_STYLES), p=[0.28, 0.5, 0.12, 0.1]))
    sc.style = style
    sc.yaw = float(rng.normal(0.0, math.radians(3.0)))
    # Cross-section: lanes per direction, optional parking lane / shoulder per side.
    lane_w = rng.uniform(2.9, 3.6)
    n_lanes = 2 if (style == "urban" and rng.random() < 0.35) else 1
    p_lane = {"urban": 0.8, "residential": 0.65, "suburban": 0.45, "rural": 0.0}[style]
    park = [rng.uniform(1.9, 2.3) if rng.random() < p_lane else rng.uniform(0.2, 0.9) for _ in range(2)]
    sc.w_lo, sc.w_hi = -(n_lanes * lane_w + park[1]), n_lanes * lane_w + park[0]
    sc.lane_w, sc.n_lanes = lane_w, n_lanes
    ego_lane = int(rng.integers(0, n_lanes))
    sc.w_v = float(-(ego_lane + 0.5) * lane_w + rng.normal(0.0, 0.25))
    sc.road_albedo = rng.uniform(0.31, 0.36)
    sc.terrain_albedo = rng.uniform(0.36, 0.44)
    sc.patch_level = rng.uniform(0.74, 0.9)  # share of dark asphalt patches: ~15 % .. ~3.5 %
    sc.marking = (rng.random() < 0.75, rng.random() < 0.5)  # centre / lane dashes, edge lines
    sc.salt = int(rng.integers(0, 2**31 - 1))
    if not lidar.ego_mask:  # the recording car (roof, bonnet / boot) hides the steepest beams
        sc.box(0.0, sc.w_v, 1.6, 1.3, 0.0, height - 0.4, EGO, 0.0)
        sc.box(-0.3, sc.w_v, 4.4, 1.8, 0.0, height - 0.85, EGO, 0.0)
    return sc, park


def _side_streets(sc: Scene, rng) -> list[tuple[float, float]]:
    """Side streets / intersections along u; returns the gaps (u spans) they cut in façades and sidewalks."""
    gaps: list[tuple[float, float]] = []
    crossings: list[tuple[float, float]] = []
    p_cross = [0.8, 0.2, 0.0] if sc.style == "rural" else [0.5, 0.38, 0.12]
    for _ in range(int(rng.choice([0, 1, 2], p=p_cross))):
        uc, half = rng.uniform(-45, 45), rng.uniform(3.5, 7.0)
        crossings.append((uc, half))
        gaps.append((uc - half - 2.0, uc + half + 2.0))
    sc.crossings = crossings
    return gaps


def _sidewalk(sc: Scene, side: int, edge, verge, walk, curb_h, gaps, rng) -> None:
    """Sidewalk segments (their street-facing face is the curb), with driveways between some."""
    alb = rng.uniform(0.31, 0.38)
    u = -_FAR
    while u < _FAR:
        seg = rng.uniform(6, 14)
        if not _overlaps(u, u + seg, gaps):
            sc.box(u + 0.5 * seg, side * (edge + verge + 0.5 * walk), seg, walk, 0.0, curb_h, SIDEWALK, alb)
            if verge > 0.0:  # the curb itself
                sc.box(u + 0.5 * seg, side * (edge + 0.1), seg, 0.2, 0.0, curb_h, SIDEWALK, alb)
        u += seg + (rng.uniform(2.5, 4) if rng.random() < 0.12 else 0.0)  # driveways


def _parked_cars(sc: Scene, side: int, edge, park_w, gaps, rng) -> None:
    p_park = {"urban": 0.75, "residential": 0.6, "suburban": 0.45, "rural": 0.1}[sc.style]
    u = -_FAR + rng.uniform(0, 6)
    while u < _FAR:
        length = rng.uniform(4.6, 6.0)
        uc, wc = u + 0.5 * length, side * (edge - 0.5 * park_w - rng.uniform(-0.1, 0.15))
        beside_ego = abs(uc) < 5.0 and rng.random() < 0.85  # KITTI rarely has a car right alongside
        if rng.random() < p_park and not _overlaps(u, u + length, gaps) and _free(sc, uc, wc) and not beside_ego:
            add_car(sc, uc, wc, rng.normal(0, 0.03) + (math.pi if rng.random() < 0.5 else 0.0), rng)
        u += length + (rng.uniform(0.4, 2.0) if rng.random() < 0.8 else rng.uniform(4, 15))


def _poles(sc: Scene, side: int, edge, walk, rng) -> None:
    """Poles (street lights, some with signs) and posts at the curb."""
    spacing = rng.uniform(18, 40)
    u = -_FAR + rng.uniform(0, spacing)
    while u < _FAR:
        wp = side * (edge + rng.uniform(0.3, 0.7))
        sc.cyl(u, wp, rng.uniform(0.06, 0.14), 0.0, rng.uniform(4.5, 9.0), POLE, object_albedo(rng, "pole"))
        if rng.random() < 0.35:
            z = rng.uniform(1.9, 2.6)
            sc.box(u, wp, 0.04, rng.uniform(0.5, 0.8), z, z + rng.uniform(0.5, 0.8), SIGN, object_albedo(rng, "sign"),
                   yaw=float(rng.choice([0.0, math.pi / 2])))
        u += spacing * rng.uniform(0.7, 1.3)
    for _ in range(int(rng.integers(0, 5))):
        wp = side * (edge + rng.uniform(0.2, max(0.3, walk - 0.2)))
        sc.cyl(rng.uniform(-50, 50), wp, rng.uniform(0.04, 0.1), 0.0, rng.uniform(0.8, 3.0), POLE,
               object_albedo(rng, "pole"))


def _street_trees(sc: Scene, side: int, edge, verge, walk, gaps, rng) -> None:
    if rng.random() < {"urban": 0.55, "residential": 0.85, "suburban": 0.75, "rural": 0.35}[sc.style]:
        spacing = rng.uniform(5, 14)
        u = -_FAR + rng.uniform(0, spacing)
        if verge > 0.0:
            wt = edge + 0.5 * verge
        else:
            wt = edge + (rng.uniform(0.6, max(0.7, walk - 0.4)) if walk else rng.uniform(1.5, 5))
        while u < _FAR:
            if not any(a < u < b for a, b in gaps) and rng.random() < 0.85:
                add_tree(sc, u, side * (wt + rng.normal(0, 0.2)), rng)
            u += spacing * rng.uniform(0.8, 1.2)


def _fields(sc: Scene, side: int, edge, w_edge, gaps, rng) -> None:
    """Open land: guard rails, bushes, scattered trees, a tree line, the odd row of houses."""
    if sc.style == "rural" and rng.random() < 0.4:
        zr = rng.uniform(0.5, 0.75)
        sc.box(0.0, side * (edge + 0.6), 2 * _FAR, 0.08, zr - 0.3, zr, METAL, object_albedo(rng, "metal"))
        for u in np.arange(-_FAR, _FAR, 4.0):
            sc.box(float(u), side * (edge + 0.65), 0.12, 0.12, 0.0, zr, METAL, object_albedo(rng, "metal"))
    for _ in range(int(rng.integers(6, 20))):
        add_bush(sc, rng.uniform(-60, 60), side * (w_edge + rng.uniform(1.0, 20.0)), rng)
    for _ in range(int(rng.integers(2, 10))):  # scattered trees in the field
        add_tree(sc, rng.uniform(-60, 60), side * (w_edge + rng.uniform(2.0, 20.0)), rng)
    w_line = w_edge + rng.uniform(5, 28)
    u = -_FAR
    while u < _FAR:
        if rng.random() < 0.75:
            add_tree(sc, u, side * (w_line + rng.normal(0, 1.5)), rng, scale=rng.uniform(0.8, 1.4))
        u += rng.uniform(3, 9)
    if rng.random() < 0.4:
        add_building_row(sc, side, w_line + rng.uniform(5, 25), -_FAR, _FAR, rng, "houses", gaps)


def _front_yards(sc: Scene, side: int, w_edge, gaps, rng) -> None:
    """Hedges, fences and walls along the front of the yards."""
    u = -_FAR
    while u < _FAR:
        seg = rng.uniform(8, 25)
        kind = rng.choice(["hedge", "fence", "wall", "none"], p=[0.5, 0.25, 0.1, 0.15])
        if not _overlaps(u, u + seg, gaps):
            wf = side * (w_edge + rng.uniform(0.1, 0.6))
            if kind == "hedge":
                sc.box(u + 0.5 * seg, wf, seg, rng.uniform(0.5, 1.2), 0.0, rng.uniform(0.8, 2.2), FOLIAGE,
                       object_albedo(rng, "foliage"), density=rng.uniform(2.5, 6.0))
            elif kind == "fence":
                sc.box(u + 0.5 * seg, wf, seg, 0.06, 0.0, rng.uniform(0.9, 1.8), FENCE, object_albedo(rng, "fence"),
                       density=rng.uniform(4.0, 30.0))
            elif kind == "wall":
                sc.box(u + 0.5 * seg, wf, seg, 0.25, 0.0, rng.uniform(0.5, 1.5), WALL, object_albedo(rng, "wall"))
        u += seg + (rng.uniform(1.5, 4) if rng.random() < 0.3 else 0.0)


def _residential(sc: Scene, side: int, w_edge, gaps, rng) -> None:
    """Front yards with hedges / fences / walls / bushes / trees, houses, gardens, the next street."""
    yard = rng.uniform(2.0, 8.0)
    _front_yards(sc, side, w_edge, gaps, rng)
    for _ in range(int(rng.integers(6, 22))):
        uu = rng.uniform(-70, 70)
        if not any(a < uu < b for a, b in gaps):
            wy = side * (w_edge + rng.uniform(0.8, yard + 2))
            (add_bush if rng.random() < 0.6 else add_tree)(sc, uu, wy, rng)
    add_building_row(sc, side, w_edge + yard, -_FAR, _FAR, rng, "houses", gaps)
    for _ in range(int(rng.integers(6, 18))):  # gardens behind / between the houses
        add_tree(sc, rng.uniform(-80, 80), side * (w_edge + yard + rng.uniform(6, 25)), rng,
                 scale=rng.uniform(0.9, 1.5))
    # The next street's houses behind the gardens.
    add_building_row(sc, side, w_edge + yard + rng.uniform(22, 40), -_FAR, _FAR, rng, "houses", gaps)


def _roadside(sc: Scene, side: int, park_w: float, gaps, rng) -> None:
    """Everything beside the road on one side (+1 left, -1 right): curb and sidewalk, parked cars,
    poles, street trees, pedestrians, then fields, city blocks or houses with yards."""
    style = sc.style
    edge = sc.w_hi if side > 0 else -sc.w_lo
    curb_h = rng.uniform(0.08, 0.17)
    walk = rng.uniform(1.5, 4.0) if style != "rural" else 0.0
    # Grass verge between the road and the sidewalk (street trees stand on it).
    p_verge = {"urban": 0.2, "residential": 0.5, "suburban": 0.5, "rural": 0.0}[style]
    verge = rng.uniform(0.8, 3.0) if rng.random() < p_verge else 0.0
    open_side = style == "rural" or (style == "suburban" and rng.random() < 0.5)
    if walk > 0.0:
        _sidewalk(sc, side, edge, verge, walk, curb_h, gaps, rng)
    if park_w > 1.5:
        _parked_cars(sc, side, edge, park_w, gaps, rng)
    _poles(sc, side, edge, walk, rng)
    _street_trees(sc, side, edge, verge, walk, gaps, rng)
    if walk > 0:  # pedestrians
        for _ in range(int(rng.poisson(1.5 if style == "urban" else 0.6))):
            add_person(sc, rng.uniform(-40, 40), side * (edge + rng.uniform(0.3, walk)), rng)
    w_edge = edge + verge + walk
    if open_side:
        _fields(sc, side, edge, w_edge, gaps, rng)
    elif style == "urban":
        add_building_row(sc, side, w_edge + rng.uniform(0.0, 1.5), -_FAR, _FAR, rng, "urban", gaps)
        # The block behind, seen through gaps and alleys.
        add_building_row(sc, side, w_edge + rng.uniform(20, 35), -_FAR, _FAR, rng, "urban", gaps)
    else:
        _residential(sc, side, w_edge, gaps, rng)


def _cross_streets(sc: Scene, rng) -> None:
    """Façades further down each side street, trees, a car or two."""
    for uc, half in sc.crossings:
        for side in (+1, -1):
            edge = sc.w_hi if side > 0 else -sc.w_lo
            for _ in range(int(rng.integers(1, 4))):
                sc.box(uc + rng.normal(0, 1.0), side * rng.uniform(edge + 10, 70), 2 * half + rng.uniform(4, 14),
                       rng.uniform(6, 15), 0.0, rng.uniform(4, 18), BUILDING, object_albedo(rng, "building"),
                       windows=(rng.uniform(2, 4), rng.uniform(0.25, 0.5)))
            if rng.random() < 0.5:
                add_car(sc, uc + rng.uniform(-0.5, 0.5) * half, side * rng.uniform(edge + 3, 40),
                        math.pi / 2 + rng.normal(0, 0.05), rng)
            for _ in range(int(rng.integers(0, 3))):
                add_tree(sc, uc + side * (half + rng.uniform(1, 3)), side * rng.uniform(edge + 4, 40), rng)


def _street_ends(sc: Scene, ends, rng) -> None:
    """At each end (u ahead and behind): a façade or a tree line across the street."""
    for ue in ends:
        if rng.random() < 0.6:
            sc.box(ue + np.sign(ue) * 6, rng.normal(0, 4), rng.uniform(8, 14), rng.uniform(30, 70), 0.0,
                   rng.uniform(5, 20), BUILDING, object_albedo(rng, "building"),
                   windows=(rng.uniform(2, 4), rng.uniform(0.25, 0.5)), yaw=rng.normal(0, 0.15))
        else:
            for wt in np.arange(-30, 30, rng.uniform(3, 6)):
                add_tree(sc, ue + rng.normal(0, 2), float(wt), rng, scale=rng.uniform(0.9, 1.3))


def _traffic(sc: Scene, rng) -> None:
    """Moving cars in the lanes (same direction on the right, oncoming on the left) and a cyclist."""
    for _ in range(int(rng.poisson(1.6 if sc.style != "rural" else 1.0))):
        k = int(rng.integers(0, sc.n_lanes))
        same_dir = rng.random() < 0.5
        wl = (-1 if same_dir else 1) * (k + 0.5) * sc.lane_w + rng.normal(0, 0.2)
        uu = rng.uniform(6, 60) * (1 if rng.random() < 0.6 else -1)
        if _free(sc, uu, wl):
            add_car(sc, uu, wl, (0.0 if same_dir else math.pi) + rng.normal(0, 0.03), rng)
    if rng.random() < 0.25:  # a cyclist near the right edge
        wc = sc.w_lo + rng.uniform(0.6, 1.2)
        uu = rng.uniform(5, 40) * (1 if rng.random() < 0.5 else -1)
        if _free(sc, uu, wc, 1.0, 0.5):
            sc.box(uu, wc, 1.7, 0.12, 0.3, 0.9, METAL, object_albedo(rng, "metal"))
            add_person(sc, uu, wc, rng)


def build_scene(rng: np.random.Generator, lidar: Lidar) -> Scene:
    """Random street layout around the vehicle (street frame: u along, w across, w = 0 centre line)."""
    sc, park = _street(rng, lidar)
    gaps = _side_streets(sc, rng)
    ends = (rng.uniform(30, 110), -rng.uniform(30, 110))  # T-junction / bend ahead and behind
    for side in (+1, -1):
        _roadside(sc, side, park[0] if side > 0 else park[1], gaps, rng)
    _cross_streets(sc, rng)
    _street_ends(sc, ends, rng)
    _traffic(sc, rng)
    return sc
