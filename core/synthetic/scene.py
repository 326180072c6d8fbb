# SPDX-License-Identifier: GPL-3.0-or-later
"""The analytic campus: a 2.5D height field z(x, y) with analytic gradient and material.

The surface is one height per map position (no overhangs, vertical walls are discontinuities),
built in *block coordinates* ``u = x - origin_e`` (east) and ``v = (y - origin_n) mod L``
(north, periodic): one layout block of length ``L`` is repeated along the flight direction.
Layers, bottom to top:

* grass terrain: ``ground_z + sum_k A_k sin(k_u u + k_v v + phi_k)`` (a few cm of bumps with
  slopes up to ~20 deg; ``k_v`` is a whole number of periods per block so blocks tile);
* flat zones: sidewalks and a plaza (horizontal, 15 cm kerb), a crowned road, the
  artificial-turf pitch (horizontal);
* objects: buildings with gable or hip roofs (planar facets, slopes 10-45 deg, any
  orientation), trees (paraboloid crowns with sinusoidal bumps), granite blocks (tilted,
  domed tops).

``Scene.surface(x, y)`` evaluates everything vectorised; ``Scene.cast_shadow(x, y, z, sun)``
ray-marches the height field toward the sun (see :func:`Scene.cast_shadow`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .materials import CERAMIC, GRANITE, GRASS, METAL, PAVEMENT, RED_TILE, TURF, VEGETATION

# ---------------------------------------------------------------------------------------------
# Objects. Each has: bbox (u0, u1, v0, v1) in block coordinates, z_max, label,
# evaluate(u, v) -> (inside, z, dz/du, dz/dv, facet) and ray_interval(u0, v0, du, dv).


def _slab(o, d, half):
    """Ray parameter interval where |o + s d| <= half (arrays); empty gives lo > hi."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        s1 = (-half - o) * inv
        s2 = (half - o) * inv
    lo = np.where(d == 0.0, np.where(np.abs(o) <= half, -np.inf, np.inf), np.minimum(s1, s2))
    hi = np.where(d == 0.0, np.where(np.abs(o) <= half, np.inf, -np.inf), np.maximum(s1, s2))
    return lo, hi


@dataclass(frozen=True)
class _RotatedRect:
    """A rectangle of half-sizes (a along the axis, b across) around (cu, cv); the axis makes
    ``psi_rad`` counter-clockwise from east."""

    cu: float
    cv: float
    a: float
    b: float
    psi_rad: float

    def local(self, u, v):
        c, s = np.cos(self.psi_rad), np.sin(self.psi_rad)
        du, dv = u - self.cu, v - self.cv
        return du * c + dv * s, -du * s + dv * c

    def to_map_gradient(self, gs, gt):
        c, s = np.cos(self.psi_rad), np.sin(self.psi_rad)
        return gs * c - gt * s, gs * s + gt * c

    @property
    def bbox(self):
        c, s = abs(np.cos(self.psi_rad)), abs(np.sin(self.psi_rad))
        hu, hv = c * self.a + s * self.b, s * self.a + c * self.b
        return (self.cu - hu, self.cu + hu, self.cv - hv, self.cv + hv)

    def ray_interval(self, u0, v0, du, dv):
        so, to = self.local(u0, v0)
        c, s = np.cos(self.psi_rad), np.sin(self.psi_rad)
        sd, td = du * c + dv * s, -du * s + dv * c
        lo1, hi1 = _slab(so, sd, self.a)
        lo2, hi2 = _slab(to, td, self.b)
        return np.maximum(lo1, lo2), np.minimum(hi1, hi2)


@dataclass(frozen=True)
class Building(_RotatedRect):
    """Rectangular building, eaves at ``base_z + eave_h``, roof facets of one slope.

    Gable: two facets, ridge along the long axis. Hip: four facets (equal slopes).
    Facet ids: 0 faces +t (left of the axis), 1 faces -t, 2 faces +s, 3 faces -s (hip only).
    """

    base_z: float = 0.0
    eave_h: float = 4.0
    slope_deg: float = 30.0
    hip: bool = False
    label: int = RED_TILE

    @property
    def tan_slope(self) -> float:
        return float(np.tan(np.radians(self.slope_deg)))

    @property
    def z_max(self) -> float:
        return self.base_z + self.eave_h + self.tan_slope * self.b

    def evaluate(self, u, v):
        s, t = self.local(u, v)
        inside = (np.abs(s) <= self.a) & (np.abs(t) <= self.b)
        k = self.tan_slope
        side = self.b - np.abs(t)
        gs = np.zeros_like(s)
        gt = -k * np.sign(t)
        facet = np.where(t >= 0, 0, 1).astype(np.int8)
        rise = side
        if self.hip:
            end = self.a - np.abs(s)
            on_end = end < side
            rise = np.where(on_end, end, side)
            gs = np.where(on_end, -k * np.sign(s), 0.0)
            gt = np.where(on_end, 0.0, gt)
            facet = np.where(on_end, np.where(s >= 0, 2, 3), facet).astype(np.int8)
        z = self.base_z + self.eave_h + k * rise
        gu, gv = self.to_map_gradient(gs, gt)
        return inside, z, gu, gv, facet

    def facet_downslope(self, facet: int) -> tuple[float, float]:
        """(compass azimuth deg, slope deg) of a facet's downslope direction."""
        axis = np.array([np.cos(self.psi_rad), np.sin(self.psi_rad)])
        left = np.array([-np.sin(self.psi_rad), np.cos(self.psi_rad)])
        d = {0: left, 1: -left, 2: axis, 3: -axis}[int(facet)]
        return float(np.degrees(np.arctan2(d[0], d[1])) % 360.0), float(self.slope_deg)

    @property
    def facets(self) -> tuple[int, ...]:
        return (0, 1, 2, 3) if self.hip else (0, 1)


@dataclass(frozen=True)
class GraniteBlock(_RotatedRect):
    """A granite block: vertical sides, top ``side_h + tilt + dome`` above ``base_z``."""

    base_z: float = 0.0
    side_h: float = 0.6
    tilt_s: float = 0.0        # top-plane gradient along the axis
    tilt_t: float = 0.0        # and across it
    dome_h: float = 0.2
    label: int = GRANITE

    @property
    def z_max(self) -> float:
        return (self.base_z + self.side_h + abs(self.tilt_s) * self.a + abs(self.tilt_t) * self.b
                + self.dome_h)

    def evaluate(self, u, v):
        s, t = self.local(u, v)
        inside = (np.abs(s) <= self.a) & (np.abs(t) <= self.b)
        ps, pt = np.pi / (2.0 * self.a), np.pi / (2.0 * self.b)
        cs, ct = np.cos(ps * s), np.cos(pt * t)
        z = self.base_z + self.side_h + self.tilt_s * s + self.tilt_t * t + self.dome_h * cs * ct
        gs = self.tilt_s - self.dome_h * ps * np.sin(ps * s) * ct
        gt = self.tilt_t - self.dome_h * pt * cs * np.sin(pt * t)
        gu, gv = self.to_map_gradient(gs, gt)
        return inside, z, gu, gv, np.zeros(s.shape, dtype=np.int8)


@dataclass(frozen=True)
class Tree:
    """A tree crown: paraboloid of height ``crown_h`` over radius ``radius`` on top of a
    trunk (crown base at ``base_z``), with sinusoidal bumps ``(k_u, k_v, phase, amp)``
    relative to the centre."""

    cu: float
    cv: float
    radius: float
    base_z: float
    crown_h: float
    bumps: tuple[tuple[float, float, float, float], ...] = ()
    label: int = VEGETATION

    @property
    def bbox(self):
        r = self.radius
        return (self.cu - r, self.cu + r, self.cv - r, self.cv + r)

    @property
    def z_max(self) -> float:
        return self.base_z + self.crown_h + sum(abs(b[3]) for b in self.bumps)

    def evaluate(self, u, v):
        du, dv = u - self.cu, v - self.cv
        r2 = (du * du + dv * dv) / (self.radius ** 2)
        inside = r2 <= 1.0
        z = self.base_z + self.crown_h * (1.0 - r2)
        gu = -2.0 * self.crown_h * du / self.radius ** 2
        gv = -2.0 * self.crown_h * dv / self.radius ** 2
        for ku, kv, ph, amp in self.bumps:
            arg = ku * du + kv * dv + ph
            z = z + amp * np.sin(arg)
            c = amp * np.cos(arg)
            gu = gu + ku * c
            gv = gv + kv * c
        return inside, z, gu, gv, np.zeros(np.shape(u), dtype=np.int8)

    def ray_interval(self, u0, v0, du, dv):
        ou, ov = u0 - self.cu, v0 - self.cv
        b = ou * du + ov * dv                      # |d| = 1
        c = ou * ou + ov * ov - self.radius ** 2
        disc = b * b - c
        root = np.sqrt(np.maximum(disc, 0.0))
        lo = np.where(disc >= 0, -b - root, np.inf)
        hi = np.where(disc >= 0, -b + root, -np.inf)
        return lo, hi


# ---------------------------------------------------------------------------------------------
# Zones: axis-aligned strips (u0 <= u < u1), optionally limited in v.


@dataclass(frozen=True)
class FlatZone:
    u0: float
    u1: float
    z: float
    label: int
    v0: float = -np.inf
    v1: float = np.inf

    def contains(self, u, v):
        return (u >= self.u0) & (u < self.u1) & (v >= self.v0) & (v < self.v1)

    def evaluate(self, u, v):
        return np.full(u.shape, self.z), np.zeros(u.shape), np.zeros(u.shape)


@dataclass(frozen=True)
class RoadZone(FlatZone):
    """A road with a parabolic crown of ``crown_h`` above its edges (at ``z``)."""

    crown_h: float = 0.12

    def evaluate(self, u, v):
        uc, hw = 0.5 * (self.u0 + self.u1), 0.5 * (self.u1 - self.u0)
        q = (u - uc) / hw
        return (self.z + self.crown_h * (1.0 - q * q), -2.0 * self.crown_h * (u - uc) / hw ** 2,
                np.zeros(u.shape))


@dataclass(frozen=True)
class Terrain:
    """Grass ground: ``z0 + sum amp sin(k_u u + k_v v + phase)``."""

    z0: float
    waves: tuple[tuple[float, float, float, float], ...]

    @property
    def z_max(self) -> float:
        return self.z0 + sum(abs(w[3]) for w in self.waves)

    @property
    def max_slope(self) -> float:
        return float(sum(abs(a) * np.hypot(ku, kv) for ku, kv, _, a in self.waves))

    def evaluate(self, u, v):
        z = np.full(np.shape(u), self.z0, dtype=np.float64)
        gu = np.zeros(np.shape(u))
        gv = np.zeros(np.shape(u))
        for ku, kv, ph, amp in self.waves:
            arg = ku * u + kv * v + ph
            z += amp * np.sin(arg)
            c = amp * np.cos(arg)
            gu += ku * c
            gv += kv * c
        return z, gu, gv


# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SurfaceSample:
    """The analytic surface at N map positions."""

    z: np.ndarray          # (N,) float64, absolute height
    dzdx: np.ndarray       # (N,) gradient, east
    dzdy: np.ndarray       # (N,) gradient, north
    label: np.ndarray      # (N,) uint8 material id
    part: np.ndarray       # (N,) int32: object index in Scene.objects, -1 ground/zones
    facet: np.ndarray      # (N,) int8: roof facet id for buildings, else 0

    @property
    def normal(self) -> np.ndarray:
        """Unit upward normals (N, 3), ``(-dz/dx, -dz/dy, 1)`` normalised."""
        n = np.stack([-self.dzdx, -self.dzdy, np.ones_like(self.z)], axis=-1)
        return n / np.linalg.norm(n, axis=1, keepdims=True)


@dataclass(frozen=True, eq=False)
class Scene:
    """The analytic campus. See the module docstring."""

    origin_e_m: float
    origin_n_m: float
    ground_z_m: float
    block_length_m: float
    width_m: float
    terrain: Terrain
    zones: tuple
    objects: tuple
    low_z_max: float = field(default=0.0)   # highest terrain or zone point (for shadows)

    # --- coordinates ---------------------------------------------------------------------
    def block_coords(self, x, y):
        u = np.asarray(x, dtype=np.float64) - self.origin_e_m
        v = np.mod(np.asarray(y, dtype=np.float64) - self.origin_n_m, self.block_length_m)
        return u, v

    @property
    def buildings(self) -> tuple[Building, ...]:
        return tuple(o for o in self.objects if isinstance(o, Building))

    # --- surface -------------------------------------------------------------------------
    def surface(self, x, y) -> SurfaceSample:
        """Height, gradient, material, object and facet at map positions (arrays)."""
        u, v = self.block_coords(np.ravel(x), np.ravel(y))
        return self._surface_uv(u, v)

    def _surface_uv(self, u, v) -> SurfaceSample:
        z, gu, gv = self.terrain.evaluate(u, v)
        label = np.full(u.shape, GRASS, dtype=np.uint8)
        part = np.full(u.shape, -1, dtype=np.int32)
        facet = np.zeros(u.shape, dtype=np.int8)
        for zone in self.zones:
            m = zone.contains(u, v)
            if np.any(m):
                z[m], gu[m], gv[m] = zone.evaluate(u[m], v[m])
                label[m] = zone.label
        for k, obj in enumerate(self.objects):
            u0, u1, v0, v1 = obj.bbox
            idx = np.nonzero((u >= u0) & (u <= u1) & (v >= v0) & (v <= v1))[0]
            if idx.size == 0:
                continue
            inside, oz, ogu, ogv, ofacet = obj.evaluate(u[idx], v[idx])
            sel = idx[inside]
            z[sel], gu[sel], gv[sel] = oz[inside], ogu[inside], ogv[inside]
            label[sel] = obj.label
            part[sel] = k
            facet[sel] = ofacet[inside]
        return SurfaceSample(z, gu, gv, label, part, facet)

    # --- shadows -------------------------------------------------------------------------
    def cast_shadow(self, x, y, z, sun_vector, step_m: float = 0.05,
                    start_m: float = 0.02, max_points: int = 2_000_000) -> np.ndarray:
        """True where the ray from (x, y, z) toward the sun meets the surface (cast shadow).

        Ray marching of the analytic height field: the ray ``p + s (d, tan e)`` (s the
        horizontal distance, d the sun's horizontal direction) is sampled every ``step_m``
        from ``start_m`` on, and a sample below the surface is a hit. Two bounds keep it
        cheap: near the ground (up to the highest terrain or zone point) the whole composite
        surface is marched; above it only the tall objects can be hit, so each object is
        marched only over the stretch where the ray crosses its footprint (exact slab or
        circle intersection, for the object and its copies in the neighbouring blocks) and is
        still below the object's highest point. Facing away from the sun (attached shadow)
        is *not* part of this mask.
        """
        sun = np.asarray(sun_vector, dtype=np.float64)
        horiz = np.hypot(sun[0], sun[1])
        x, y, z = (np.ravel(np.asarray(a, dtype=np.float64)) for a in (x, y, z))
        shadow = np.zeros(x.shape, dtype=bool)
        if horiz < 1e-12:
            return shadow  # sun at the zenith: nothing casts a shadow on a height field
        du, dv = sun[0] / horiz, sun[1] / horiz
        tan_e = sun[2] / horiz
        u0, v0 = self.block_coords(x, y)

        def march(idx, lo, hi, height_fn):
            """Mark idx as shadowed where any sample of [lo, hi] lies below height_fn."""
            n_steps = np.ceil((hi - lo) / step_m).astype(np.int64) + 1
            order = np.argsort(n_steps, kind="stable")
            idx, lo, hi, n_steps = idx[order], lo[order], hi[order], n_steps[order]
            start = 0
            while start < idx.size:
                # rays sorted by length: take as many as fit in max_points samples
                rest = n_steps[start:]
                cost = np.arange(1, rest.size + 1) * rest
                stop = start + max(1, int(np.searchsorted(cost, max_points, side="right")))
                kmax = int(n_steps[stop - 1])
                j = np.arange(kmax)[None, :]
                valid = j < n_steps[start:stop, None]
                s = np.minimum(lo[start:stop, None] + j * step_m, hi[start:stop, None])
                ii = np.broadcast_to(idx[start:stop, None], s.shape)[valid]
                sv_ = s[valid]
                hz = height_fn(u0[ii] + sv_ * du, v0[ii] + sv_ * dv)
                hit = np.zeros(s.shape, dtype=bool)
                hit[valid] = hz > z[ii] + sv_ * tan_e
                shadow[idx[start:stop]] |= hit.any(axis=1)
                start = stop

        # 1) near the ground: the whole surface, up to where the ray clears every zone/terrain
        low_mask = z < self.low_z_max
        if self.terrain.max_slope < tan_e:
            # the terrain alone rises slower than the ray: only steps at zone edges can
            # shadow a low receiver, and only within the reach of the lowest one
            reach_m = (self.low_z_max - float(z.min(initial=self.low_z_max))) / tan_e + step_m
            near_edge = np.zeros(z.shape, dtype=bool)
            for zone in self.zones:
                for edge in (zone.u0, zone.u1):
                    near_edge |= np.abs(u0 - edge) <= reach_m
                for edge in (zone.v0, zone.v1):
                    if np.isfinite(edge):
                        d = np.abs(np.mod(v0 - edge + 0.5 * self.block_length_m,
                                          self.block_length_m) - 0.5 * self.block_length_m)
                        near_edge |= d <= reach_m
            low_mask &= near_edge
        low = np.nonzero(low_mask)[0]
        if low.size:
            hi = (self.low_z_max - z[low]) / tan_e
            march(low, np.full(low.size, start_m), hi,
                  lambda su, sv: self._surface_uv(su, np.mod(sv, self.block_length_m)).z)

        # 2) tall objects, each over its own footprint stretch
        L = self.block_length_m
        z_lowest = float(z.min()) if z.size else 0.0
        for obj in self.objects:
            zmax = obj.z_max
            bu0, bu1, bv0, bv1 = obj.bbox
            # receivers that can see the object's box toward the sun: the box swept back
            # along -d by the longest possible shadow
            ext = max(zmax - z_lowest, 0.0) / tan_e
            near_u = (u0 >= bu0 - ext * max(du, 0.0)) & (u0 <= bu1 - ext * min(du, 0.0))
            near_u &= z < zmax
            if not np.any(near_u):
                continue
            for shift in (-L, 0.0, L):
                vv = v0 - shift
                near = near_u & (vv >= bv0 - ext * max(dv, 0.0)) & (vv <= bv1 - ext * min(dv, 0.0))
                near &= ~shadow
                reach = np.nonzero(near)[0]
                if reach.size == 0:
                    continue
                lo, hi = obj.ray_interval(u0[reach], vv[reach], du, dv)
                lo = np.maximum(lo, start_m) + 1e-9
                hi = np.minimum(hi, (zmax - z[reach]) / tan_e)
                ok = lo <= hi
                if not np.any(ok):
                    continue

                def height(su, sv, obj=obj, shift=shift):
                    inside, oz, _, _, _ = obj.evaluate(su, sv - shift)
                    return np.where(inside, oz, -np.inf)

                march(reach[ok], lo[ok], hi[ok], height)
        return shadow


# ---------------------------------------------------------------------------------------------
# Procedural layout


def _place_buildings(rng, u_lo, u_hi, length, base_z, max_extent_v):
    """Buildings one after another along v inside the lane [u_lo, u_hi]."""
    out = []
    v = rng.uniform(0.6, 1.5)
    half_lane = 0.5 * (u_hi - u_lo) - 0.4
    while True:
        room = min(max_extent_v, length - 0.6 - v)
        if room < 5.5:
            break
        for _ in range(200):
            a = 0.5 * rng.uniform(6.0, 13.0)
            b = 0.5 * rng.uniform(5.0, min(9.0, 2 * a))
            psi = rng.uniform(0.0, np.pi)
            c, s = abs(np.cos(psi)), abs(np.sin(psi))
            hu, hv = c * a + s * b, s * a + c * b
            if hu <= half_lane and 2 * hv <= room:
                break
        else:
            break
        cu = 0.5 * (u_lo + u_hi) + rng.uniform(-1.0, 1.0) * (half_lane - hu)
        out.append(dict(cu=cu, cv=v + hv, a=a, b=b, psi_rad=psi, base_z=base_z,
                        eave_h=rng.uniform(3.0, 7.0), slope_deg=rng.uniform(10.0, 45.0),
                        hip=bool(rng.random() < 0.5)))
        v += 2 * hv + rng.uniform(1.5, 4.0)
    return out


def _granite_cluster(rng, u_lo, u_hi, v_lo, v_hi, base_z):
    out = []
    for _ in range(300):
        if len(out) >= 12:
            break
        a, b = rng.uniform(0.8, 2.0), rng.uniform(0.5, 1.2)
        psi = rng.uniform(0.0, np.pi)
        block = GraniteBlock(cu=rng.uniform(u_lo, u_hi), cv=rng.uniform(v_lo, v_hi), a=a, b=b,
                             psi_rad=psi, base_z=base_z)
        bu0, bu1, bv0, bv1 = block.bbox
        if bu0 < u_lo or bu1 > u_hi or bv0 < v_lo or bv1 > v_hi:
            continue
        if any(not (bu1 + 0.3 < o[0] or o[1] + 0.3 < bu0 or bv1 + 0.3 < o[2] or o[3] + 0.3 < bv0)
               for o in (g.bbox for g in out)):
            continue
        tilt = rng.uniform(0.0, 0.35)
        direction = rng.uniform(0.0, 2 * np.pi)
        side = rng.uniform(0.45, 0.9)
        out.append(GraniteBlock(cu=block.cu, cv=block.cv, a=a, b=b, psi_rad=psi, base_z=base_z,
                                side_h=side + tilt * max(a, b), tilt_s=tilt * np.cos(direction),
                                tilt_t=tilt * np.sin(direction), dome_h=rng.uniform(0.08, 0.25)))
    return out


def _trees(rng, u_lo, u_hi, length, ground_z):
    out = []
    for _ in range(400):
        r = rng.uniform(2.0, 3.6)
        cu, cv = rng.uniform(u_lo + r, u_hi - r), rng.uniform(r + 0.4, length - r - 0.4)
        if cv - r < 0.4 or cv + r > length - 0.4:
            continue
        if any(np.hypot(cu - t.cu, cv - t.cv) < r + t.radius + 0.4 for t in out):
            continue
        bumps = []
        for _ in range(3):
            lam = rng.uniform(0.9, 1.6)
            ang = rng.uniform(0.0, 2 * np.pi)
            k = 2 * np.pi / lam
            bumps.append((k * np.cos(ang), k * np.sin(ang), rng.uniform(0, 2 * np.pi),
                          rng.uniform(0.03, 0.05)))
        out.append(Tree(cu=cu, cv=cv, radius=r, base_z=ground_z + rng.uniform(2.0, 4.0),
                        crown_h=r * rng.uniform(0.45, 0.6), bumps=tuple(bumps)))
    return out


def build_scene(config) -> Scene:
    """The campus of a :class:`~.config.SurveyConfig` (layout from its seed)."""
    rng = np.random.default_rng([int(config.seed), 0x5CE4E])
    L = float(config.block_length_m)
    W = float(config.scene_width_m)
    g = float(config.ground_z_m)
    f = W / 102.4  # lanes are laid out for the default 102.4 m and scale with the width

    def lane(a, b):
        return a * f, b * f

    # grass: a few gentle waves, whole numbers of periods per block along v
    waves = []
    for amp in (0.03, 0.025, 0.02, 0.015):
        lam = rng.uniform(1.6, 4.0)
        ang = rng.uniform(0.0, np.pi)
        k = 2 * np.pi / lam
        m = np.round(k * np.sin(ang) * L / (2 * np.pi))
        waves.append((k * np.cos(ang), 2 * np.pi * m / L, rng.uniform(0, 2 * np.pi), amp))
    terrain = Terrain(g, tuple(waves))

    kerb = g + 0.15
    zones = [
        FlatZone(*lane(19.0, 22.0), z=kerb, label=PAVEMENT),
        RoadZone(*lane(22.0, 29.0), z=g + 0.02, label=PAVEMENT, crown_h=0.12),
        FlatZone(*lane(29.0, 32.0), z=kerb, label=PAVEMENT),
        FlatZone(*lane(36.0, 68.0), z=g + 0.03, label=TURF, v0=1.5, v1=L - 1.5),
        FlatZone(*lane(86.0, 102.4 + 1.0), z=kerb, label=PAVEMENT),
    ]
    low_z_max = max([terrain.z_max] + [z.z + getattr(z, "crown_h", 0.0) for z in zones]) + 1e-6

    # lane A: enough buildings that short blocks still get all three roof materials
    extent = min(14.0, L / 2 - 1.5)
    specs = _place_buildings(rng, *lane(2.0, 19.0), L, g, max_extent_v=extent)
    while len(specs) < 2 and extent > 6.0:
        extent -= 1.0
        specs = _place_buildings(rng, *lane(2.0, 19.0), L, g, max_extent_v=extent)
    objects: list = []
    # plaza: granite clusters and buildings alternating along v, starting with granite
    v = 0.6
    plaza_lo, plaza_hi = lane(86.5, 101.8)
    plaza_specs = []
    granite = []
    turn = 0
    while v < L - 3.0:
        if turn % 2 == 0:
            depth = min(rng.uniform(5.0, 8.0), L - 0.6 - v)
            granite += _granite_cluster(rng, plaza_lo, plaza_hi, v, v + depth, kerb)
            v += depth + 0.8
        else:
            placed = _place_buildings(rng, plaza_lo, plaza_hi, L - v, kerb,
                                      max_extent_v=min(13.0, L - v - 0.6))[:1]
            for p in placed:
                p["cv"] += v
                plaza_specs.append(p)
                v = p["cv"] + (p["cv"] - v) + 1.0
            if not placed:
                break
        turn += 1
    specs += plaza_specs
    roofs = [RED_TILE, CERAMIC, METAL]
    order = list(rng.permutation(3))
    for i, spec in enumerate(specs):
        if i % 3 == 0 and i:
            order = list(rng.permutation(3))
        objects.append(Building(**spec, label=roofs[order[i % 3]]))
    objects += granite
    # a row of granite benches on the grass strip between the road and the pitch
    u_lo, u_hi = lane(32.4, 35.6)
    v = rng.uniform(0.5, 2.0)
    while True:
        a, b = rng.uniform(0.8, 1.8), rng.uniform(0.5, 0.75)
        if v + 2 * a > L - 0.5:
            break
        tilt, direction = rng.uniform(0.0, 0.3), rng.uniform(0.0, 2 * np.pi)
        objects.append(GraniteBlock(
            cu=0.5 * (u_lo + u_hi) + rng.uniform(-0.5, 0.5) * (u_hi - u_lo - 2 * b),
            cv=v + a, a=a, b=b, psi_rad=np.pi / 2 + rng.uniform(-0.1, 0.1), base_z=g,
            side_h=rng.uniform(0.45, 0.8) + tilt * a, tilt_s=tilt * np.cos(direction),
            tilt_t=tilt * np.sin(direction), dome_h=rng.uniform(0.08, 0.25)))
        v += 2 * a + rng.uniform(1.0, 3.0)
    objects += _trees(rng, *lane(71.0, 86.0), L, g)
    return Scene(origin_e_m=float(config.origin_e_m), origin_n_m=float(config.origin_n_m),
                 ground_z_m=g, block_length_m=L, width_m=W, terrain=terrain,
                 zones=tuple(zones), objects=tuple(objects), low_z_max=low_z_max)


def describe_scene(scene: Scene) -> dict:
    """A JSON-ready summary of the layout (block coordinates and map coordinates)."""
    def world(u, v):
        return [scene.origin_e_m + u, scene.origin_n_m + v]

    buildings = []
    for k, b in enumerate(scene.objects):
        if not isinstance(b, Building):
            continue
        facets = []
        for fid in b.facets:
            az, sl = b.facet_downslope(fid)
            facets.append({"facet": fid, "downslope_azimuth_deg": round(az, 6), "slope_deg": sl})
        buildings.append({
            "object": k, "label": b.label, "roof": "hip" if b.hip else "gable",
            "centre_en_m": world(b.cu, b.cv), "length_m": 2 * b.a, "width_m": 2 * b.b,
            "axis_azimuth_deg": round(float(np.degrees(np.arctan2(np.cos(b.psi_rad),
                                                                  np.sin(b.psi_rad))) % 360.0), 6),
            "eave_z_m": b.base_z + b.eave_h, "ridge_z_m": b.z_max, "slope_deg": b.slope_deg,
            "facets": facets})
    trees = [{"object": k, "centre_en_m": world(t.cu, t.cv), "radius_m": t.radius,
              "top_z_m": t.base_z + t.crown_h}
             for k, t in enumerate(scene.objects) if isinstance(t, Tree)]
    blocks = [{"object": k, "centre_en_m": world(o.cu, o.cv), "length_m": 2 * o.a,
               "width_m": 2 * o.b, "top_z_m": o.z_max}
              for k, o in enumerate(scene.objects) if isinstance(o, GraniteBlock)]
    return {"block_length_m": scene.block_length_m, "width_m": scene.width_m,
            "origin_en_m": [scene.origin_e_m, scene.origin_n_m], "ground_z_m": scene.ground_z_m,
            "note": "one block; it repeats every block_length_m to the north",
            "buildings": buildings, "trees": trees, "granite_blocks": blocks}
