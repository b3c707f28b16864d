"""Scene primitives and the objects built from them.

`Scene` holds boxes, vertical cylinders and ellipsoids in the world frame (origin at the
sensor, the ground near z = -height) and the street layout that shades ground hits. Objects are
placed in street coordinates (u along the street, w across, metres) with z measured up from the
ground; `add_car`, `add_tree`, `add_bush`, `add_person` and `add_building_row` add the
primitives of one object each, drawing their sizes and albedos from the given generator.
"""

from __future__ import annotations

import math

import numpy as np

from lidarup_jax.data.synthetic.materials import BUILDING, CAR, CAR_GLASS, FOLIAGE, PERSON, PLATE, TRUNK, TYRE

# Box columns: cx cy cz hx hy hz yaw material albedo density win_period win_frac
_BOX_COLS = 12
# Cylinder columns: cx cy z0 z1 radius material albedo
_CYL_COLS = 7
# Ellipsoid columns: cx cy cz rx ry rz yaw material albedo density
_ELL_COLS = 10


class Scene:
    """Primitive lists in the world frame (origin at the sensor, ground near z = -height)."""

    def __init__(self, rng: np.random.Generator, height: float):
        self.height = height
        # Ground plane z = -height + gx x + gy y (grade and camber relative to the vehicle).
        self.gx = float(rng.normal(0.0, 0.012))
        self.gy = float(rng.normal(0.0, 0.008))
        self.boxes: list[list[float]] = []
        self.cyls: list[list[float]] = []
        self.ells: list[list[float]] = []
        # Street frame: axis yaw and the vehicle's lateral position w_v; the layout below is
        # filled in by build_scene and read when shading ground hits.
        self.yaw = 0.0
        self.w_v = 0.0
        self.style = "urban"
        self.w_lo, self.w_hi = -3.5, 3.5  # road edges (w)
        self.lane_w, self.n_lanes = 3.5, 1
        self.crossings: list[tuple[float, float]] = []  # (u centre, half width) of side streets
        self.road_albedo, self.terrain_albedo, self.patch_level = 0.33, 0.4, 0.85
        self.marking = (True, False)  # centre / lane dashes, edge lines
        self.salt = 0

    # -- frames -------------------------------------------------------------------------------
    def to_world(self, u, w):
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        w = w - self.w_v
        return c * u - s * w, s * u + c * w

    def ground_z(self, x, y):
        return -self.height + self.gx * x + self.gy * y

    # -- primitives (street coordinates; z measured up from the ground at the centre) ----------
    def box(self, u, w, length, width, z0, z1, mat, albedo, yaw=0.0, density=0.0, windows=(0.0, 0.0)):
        x, y = self.to_world(u, w)
        g = self.ground_z(x, y)
        bottom = g + z0 - (0.4 if z0 <= 0.0 else 0.0)  # bury ground-standing boxes a little
        top = g + z1
        self.boxes.append([x, y, 0.5 * (bottom + top), 0.5 * length, 0.5 * width, 0.5 * (top - bottom),
                           self.yaw + yaw, mat, albedo, density, windows[0], windows[1]])

    def cyl(self, u, w, radius, z0, z1, mat, albedo):
        x, y = self.to_world(u, w)
        g = self.ground_z(x, y)
        self.cyls.append([x, y, g + z0 - (0.3 if z0 <= 0.0 else 0.0), g + z1, radius, mat, albedo])

    def ell(self, u, w, zc, rx, ry, rz, mat, albedo, density=0.0, yaw=0.0):
        x, y = self.to_world(u, w)
        g = self.ground_z(x, y)
        self.ells.append([x, y, g + zc, rx, ry, rz, self.yaw + yaw, mat, albedo, density])

    def arrays(self):
        def arr(rows, cols):
            return np.asarray(rows, dtype=np.float64).reshape(-1, cols)

        return arr(self.boxes, _BOX_COLS), arr(self.cyls, _CYL_COLS), arr(self.ells, _ELL_COLS)


def object_albedo(rng, kind: str) -> float:
    """Per-object albedo (KITTI reflectance scale, before range fall-off)."""
    r = rng.random()
    if kind == "building":
        if r < 0.1:
            return rng.uniform(0.2, 0.32)
        if r < 0.9:
            return rng.uniform(0.3, 0.6)
        return rng.uniform(0.6, 0.85)
    if kind == "car":
        if r < 0.3:
            return rng.uniform(0.02, 0.08)  # black / dark paint: weak, often zero
        if r < 0.6:
            return rng.uniform(0.15, 0.45)
        return rng.uniform(0.45, 0.9)       # white / silver
    lo, hi = {
        "foliage": (0.33, 0.45), "trunk": (0.34, 0.48), "pole": (0.12, 0.45), "person": (0.25, 0.6),
        "fence": (0.2, 0.45), "wall": (0.3, 0.55), "metal": (0.35, 0.6), "sign": (0.85, 0.99),
        "interior": (0.08, 0.4), "glass": (0.03, 0.15), "tyre": (0.02, 0.08), "plate": (0.8, 0.99),
    }[kind]
    return rng.uniform(lo, hi)


def add_car(sc: Scene, u, w, yaw, rng, kind=None):
    """A car/van as body + cabin (glass) + wheels + plates; (u, w) is the centre."""
    kind = kind or ("van" if rng.random() < 0.12 else "car")
    if kind == "van":
        length, width = rng.uniform(4.8, 6.0), rng.uniform(1.9, 2.1)
        body_top, roof = rng.uniform(1.0, 1.3), rng.uniform(2.0, 2.6)
        cabin_len = length * rng.uniform(0.75, 0.9)
    else:
        length, width = rng.uniform(3.7, 4.9), rng.uniform(1.65, 1.9)
        body_top, roof = rng.uniform(0.85, 1.0), rng.uniform(1.38, 1.6)
        cabin_len = length * rng.uniform(0.45, 0.6)
    paint = object_albedo(rng, "car")
    c, s = math.cos(yaw), math.sin(yaw)

    def at(du, dw):  # offset in the car frame -> street frame
        return u + c * du - s * dw, w + s * du + c * dw

    clearance = rng.uniform(0.18, 0.3)
    sc.box(u, w, length, width, clearance, body_top, CAR, paint, yaw=yaw)
    shift = rng.uniform(-0.12, 0.05) * length
    cu, cw = at(shift, 0.0)
    glass = object_albedo(rng, "glass")
    if kind == "van":
        sc.box(cu, cw, cabin_len, width - 0.05, body_top, roof, CAR, paint, yaw=yaw)
        fu, fw = at(shift + 0.5 * cabin_len + 0.02, 0.0)
        sc.box(fu, fw, 0.05, width - 0.2, body_top + 0.05, roof - 0.15, CAR_GLASS, glass, yaw=yaw)
    else:
        sc.box(cu, cw, cabin_len, width - 0.18, body_top, roof, CAR_GLASS, glass, yaw=yaw)
        # roof panel (painted) on top of the glass cabin
        sc.box(cu, cw, cabin_len * 0.8, width - 0.22, roof - 0.06, roof + 0.01, CAR, paint, yaw=yaw)
    tyre = object_albedo(rng, "tyre")
    for du in (-0.33 * length, 0.33 * length):
        for dw in (-0.5 * width + 0.12, 0.5 * width - 0.12):
            wu, ww = at(du, dw)
            sc.box(wu, ww, 0.62, 0.24, 0.0, clearance + 0.12, TYRE, tyre, yaw=yaw)
    for du in (-0.5 * length - 0.01, 0.5 * length + 0.01):
        pu, pw = at(du, 0.0)
        sc.box(pu, pw, 0.03, 0.52, 0.35, 0.47, PLATE, object_albedo(rng, "plate"), yaw=yaw)


def add_tree(sc: Scene, u, w, rng, scale=1.0):
    """Trunk + 1-3 overlapping volumetric crown ellipsoids (ragged, partly see-through)."""
    trunk_h = rng.uniform(1.2, 2.8) * scale
    sc.cyl(u, w, rng.uniform(0.1, 0.28) * scale, 0.0, trunk_h + 1.0, TRUNK, object_albedo(rng, "trunk"))
    foliage = object_albedo(rng, "foliage")
    density = rng.uniform(1.2, 3.5)
    crown_r = rng.uniform(1.8, 4.2) * scale
    crown_h = rng.uniform(1.2, 2.2) * crown_r
    for _ in range(int(rng.integers(1, 4))):
        du, dw = rng.normal(0, 0.3 * crown_r, 2)
        sc.ell(u + du, w + dw, trunk_h + crown_h * rng.uniform(0.45, 0.6), crown_r * rng.uniform(0.7, 1.05),
               crown_r * rng.uniform(0.7, 1.05), 0.5 * crown_h * rng.uniform(0.8, 1.05), FOLIAGE,
               foliage, density=density, yaw=rng.uniform(0, math.pi))


def add_bush(sc: Scene, u, w, rng):
    r = rng.uniform(0.4, 1.4)
    sc.ell(u, w, r * rng.uniform(0.5, 0.8), r * rng.uniform(0.8, 1.4), r, r * rng.uniform(0.6, 1.0),
           FOLIAGE, object_albedo(rng, "foliage"), density=rng.uniform(3.0, 7.0), yaw=rng.uniform(0, math.pi))


def add_person(sc: Scene, u, w, rng):
    h = rng.uniform(1.5, 1.9)
    alb = object_albedo(rng, "person")
    sc.cyl(u, w, rng.uniform(0.12, 0.18), 0.0, 0.48 * h, PERSON, alb * rng.uniform(0.6, 1.1))
    sc.cyl(u, w, rng.uniform(0.17, 0.25), 0.48 * h, 0.87 * h, PERSON, alb)
    sc.cyl(u, w, 0.1, 0.87 * h, h, PERSON, alb * 0.7)


def add_building_row(sc: Scene, side: int, w_front: float, u_from: float, u_to: float, rng, style: str,
                  gaps: list[tuple[float, float]]):
    """Façades along one side of the street (side = +1 left, -1 right), front at |w| = w_front."""
    u = u_from
    while u < u_to:
        if style == "urban":
            width, gap = rng.uniform(8, 30), (rng.uniform(0, 1.5) if rng.random() < 0.7 else rng.uniform(2, 6))
            height = rng.uniform(6, 22)
            setback = rng.uniform(-0.5, 0.8)
        else:  # houses
            width, gap = rng.uniform(7, 16), rng.uniform(2, 10)
            height = rng.uniform(4, 10)
            setback = rng.uniform(-1.5, 4.0)
        u0, u1 = u, u + width
        u = u1 + gap
        if any(a < u1 and u0 < b for a, b in gaps):
            continue
        if style != "urban" and rng.random() < 0.25:  # a garden / park instead of a house
            for _ in range(int(rng.integers(2, 6))):
                uu, ww = rng.uniform(u0, u1), side * (w_front + rng.uniform(0, 12))
                (add_tree if rng.random() < 0.6 else add_bush)(sc, uu, ww, rng)
            continue
        depth = rng.uniform(8, 16)
        wc = side * (w_front + setback + 0.5 * depth)
        alb = object_albedo(rng, "building")
        windows = (rng.uniform(2.0, 4.5), rng.uniform(0.25, 0.6)) if rng.random() < 0.8 else (0.0, 0.0)
        sc.box(0.5 * (u0 + u1), wc, width, depth, 0.0, height, BUILDING, alb, windows=windows)
        if rng.random() < 0.25:  # a lower annex / shop front / garage in front
            aw = rng.uniform(3, min(10, width))
            au = rng.uniform(u0, u1 - aw) + 0.5 * aw
            ad = rng.uniform(1.0, 3.5)
            sc.box(au, side * (w_front + setback - 0.5 * ad), aw, ad, 0.0, rng.uniform(2.5, 3.5), BUILDING,
                   object_albedo(rng, "building"), windows=(rng.uniform(2, 4), rng.uniform(0.3, 0.7)))
