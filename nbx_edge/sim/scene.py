"""Procedural indoor scenes from a seed: rooms, corridors, furniture and thin structure.

World frame: ENU (x east, y north, z up), metres, floor top at z = 0. A scene is a union of
solid primitives (nbx_edge.sim.primitives) that only touch, never interpenetrate, so every
vertex of the ground-truth mesh lies on the zero level set of the scene's SDF.

    scene = make_scene(seed=3, kind="apartment")
    scene.occupied(points)   # [N] bool, exact point-in-solid
    scene.sdf(points)        # [N] float64, negative inside
    scene.mesh()             # (vertices [V,3], faces [F,3]) ground truth
    scene.first_hit(o, d)    # [N] distance to the first surface along rays
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from nbx_edge.sim import primitives as prim
from nbx_edge.sim.tessellate import primitive_mesh

SCENE_KINDS = ("room", "apartment")
WALL_THICKNESS_M = 0.1
SLAB_THICKNESS_M = 0.1


@dataclass(frozen=True)
class ThinStructure:
    """A thin part a drone must not miss: the segment a -> b [3] (world) of one primitive."""

    kind: str  # "pole", "cable", "leg", "stem", "lamp_pole", "lamp_cable", "table_edge"
    primitive: int
    a: np.ndarray
    b: np.ndarray
    diameter_m: float


@dataclass(frozen=True)
class Door:
    """A door opening: floor center [3] in the middle of the wall, unit normal [3] (horizontal,
    across the wall), width_m, height_m, wall thickness_m."""

    center: np.ndarray
    normal: np.ndarray
    width_m: float
    height_m: float
    thickness_m: float


@dataclass
class Scene:
    """A union of primitives with its ground truth (see the module docstring for frames)."""

    kinds: np.ndarray  # int64 [P]
    params: np.ndarray  # float64 [P, 16]
    labels: list[str]  # [P] what each primitive belongs to ("wall", "table_top", ...)
    thin_structures: list[ThinStructure]
    rooms: list[tuple[np.ndarray, np.ndarray]]  # interior floor rectangles (lo [2], hi [2])
    doors: list[Door]
    ceiling_height_m: float
    has_ceiling: bool
    seed: int
    kind: str
    obbs: np.ndarray = field(init=False, repr=False)  # [P, 15] oriented bounds
    aabbs: np.ndarray = field(init=False, repr=False)  # [P, 6] world bounds
    _mesh: tuple | None = field(default=None, init=False, repr=False)

    def __post_init__(self):
        self.kinds = np.ascontiguousarray(self.kinds, dtype=np.int64)
        self.params = np.ascontiguousarray(self.params, dtype=np.float64)
        self.obbs = prim.oriented_bounds(self.kinds, self.params)
        self.aabbs = np.ascontiguousarray(prim.world_aabbs(self.obbs))

    def __len__(self) -> int:
        return len(self.kinds)

    @property
    def bounds_m(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo [3], hi [3]) of all solids, metres."""
        return self.aabbs[:, :3].min(0), self.aabbs[:, 3:].max(0)

    @property
    def free_box(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo [3], hi [3]): the interior the rooms enclose (floor to ceiling), not all free."""
        lo = np.min([r[0] for r in self.rooms], axis=0)
        hi = np.max([r[1] for r in self.rooms], axis=0)
        return np.array([lo[0], lo[1], 0.0]), np.array([hi[0], hi[1], self.ceiling_height_m])

    def _points(self, points) -> np.ndarray:
        p = np.ascontiguousarray(points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points must be [N,3], got shape {p.shape}")
        return p

    def sdf(self, points) -> np.ndarray:
        """Signed distance [N] (m) of points [N,3] to the solids; negative inside."""
        return prim.union_sdf(self.kinds, self.params, self.aabbs, self._points(points))

    def occupied(self, points) -> np.ndarray:
        """Exact point-in-solid test [N] bool for points [N,3] (surface points are free)."""
        return prim.union_inside(self.kinds, self.params, self.aabbs, self._points(points))

    def first_hit(self, origins, directions, max_range_m: float = 100.0) -> np.ndarray:
        """Distance [N] along unit directions [N,3] from origins [N,3] to the first surface
        (inf: none within max_range_m, or the origin is inside a solid). World frame."""
        o, d = self._points(origins), self._points(directions)
        if len(o) != len(d):
            raise ValueError(f"origins and directions differ in length: {len(o)} vs {len(d)}")
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        return prim.union_first_hit(self.kinds, self.params, self.aabbs, o, np.ascontiguousarray(d), float(max_range_m))

    def in_rooms(self, points) -> np.ndarray:
        """[N] bool: the point's (x, y) is inside one of the rooms' floor rectangles or in a door
        opening (the indoor space a flight may use)."""
        p = self._points(points)
        inside = np.zeros(len(p), dtype=bool)
        for lo, hi in self.rooms:
            inside |= np.all((p[:, :2] > lo) & (p[:, :2] < hi), axis=1)
        for d in self.doors:
            rel = p[:, :2] - d.center[:2]
            across = np.abs(rel @ d.normal[:2])
            along = np.abs(rel @ np.array([-d.normal[1], d.normal[0]]))
            inside |= (across <= d.thickness_m / 2 + 1e-9) & (along < d.width_m / 2) & (p[:, 2] < d.height_m)
        return inside

    def sample_free_points(self, n: int, rng: np.random.Generator, clearance_m: float = 0.3, z_range_m=(1.0, 2.0)) -> np.ndarray:
        """n points [n,3] inside the rooms, within z_range_m, at least clearance_m from any solid."""
        out = []
        got = 0
        areas = np.array([np.prod(hi - lo) for lo, hi in self.rooms])
        for _ in range(200):
            m = max(256, 4 * (n - got))
            room = rng.choice(len(self.rooms), size=m, p=areas / areas.sum())
            lo = np.array([self.rooms[i][0] for i in room])
            hi = np.array([self.rooms[i][1] for i in room])
            xy = lo + rng.random((m, 2)) * (hi - lo)
            z = rng.uniform(z_range_m[0], z_range_m[1], size=(m, 1))
            cand = np.concatenate([xy, z], axis=1)
            ok = cand[self.sdf(cand) >= clearance_m]
            out.append(ok)
            got += len(ok)
            if got >= n:
                return np.concatenate(out)[:n]
        raise RuntimeError(f"could not find {n} free points with {clearance_m} m clearance in scene seed {self.seed}")

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """Ground-truth surface (vertices [V,3] float64, faces [F,3] int64), world frame.

        Per-primitive meshes with the faces that another solid covers (touching faces: a leg's
        top under a table top, the floor under a wall) removed. Cached."""
        if self._mesh is None:
            verts, faces, owner = [], [], []
            off = 0
            for i, (k, p) in enumerate(zip(self.kinds, self.params)):
                v, f = primitive_mesh(int(k), p)
                verts.append(v)
                faces.append(f + off)
                owner.append(np.full(len(f), i, dtype=np.int64))
                off += len(v)
            V, F, own = np.concatenate(verts), np.concatenate(faces), np.concatenate(owner)
            tri = V[F]
            n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-18)
            probe = np.ascontiguousarray(tri.mean(1) + 1e-4 * n)
            covered = prim.union_sdf_excluding(self.kinds, self.params, self.aabbs, probe, own) < 0.0
            F = F[~covered]
            used = np.unique(F)
            remap = np.full(len(V), -1, dtype=np.int64)
            remap[used] = np.arange(len(used))
            self._mesh = (V[used], remap[F])
        return self._mesh

    def save_ply(self, path) -> None:
        """Write the ground-truth mesh as binary PLY."""
        from nbx_edge.sim.ply import write_ply

        write_ply(path, *self.mesh())


# ----------------------------------------------------------------------------- building


class _Builder:
    """Collects primitives, labels, thin structures and 2-D footprints while generating."""

    def __init__(self):
        self.kinds: list[int] = []
        self.params: list[np.ndarray] = []
        self.labels: list[str] = []
        self.thin: list[ThinStructure] = []
        self.door_zones: list[tuple[np.ndarray, np.ndarray]] = []  # floor rects kept clear (center, half)
        self.doors: list[Door] = []

    def add(self, kp: tuple[int, np.ndarray], label: str) -> int:
        self.kinds.append(kp[0])
        self.params.append(kp[1])
        self.labels.append(label)
        return len(self.kinds) - 1

    def add_thin(self, kp, label: str, thin_kind: str) -> int:
        i = self.add(kp, label)
        p = kp[1]
        self.thin.append(ThinStructure(thin_kind, i, p[0:3].copy(), p[3:6].copy(), 2.0 * float(p[6])))
        return i

    def clearance(self, points) -> np.ndarray:
        """SDF [N] of the primitives added so far at points [N,3] (inf when there are none)."""
        pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        if not self.kinds:
            return np.full(len(pts), np.inf)
        kinds, params = np.array(self.kinds, dtype=np.int64), np.array(self.params)
        aabbs = np.ascontiguousarray(prim.world_aabbs(prim.oriented_bounds(kinds, params)))
        return prim.union_sdf(kinds, params, aabbs, pts)


class _Placer:
    """Footprints (oriented rectangles in the floor plane) already used in a room."""

    def __init__(self, lo, hi):
        self.lo, self.hi = np.asarray(lo, float), np.asarray(hi, float)
        self.rects: list[tuple[np.ndarray, np.ndarray, float]] = []  # center, half, yaw

    @staticmethod
    def _corners(c, h, yaw):
        R = prim.yaw_rotation(yaw)[:2, :2]
        loc = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * h
        return c + loc @ R.T

    @staticmethod
    def _overlap(a, b, margin):
        ca, cb = _Placer._corners(*a), _Placer._corners(*b)
        for yaw in (a[2], b[2]):
            R = prim.yaw_rotation(yaw)[:2, :2]
            for axis in R.T:
                pa, pb = ca @ axis, cb @ axis
                if pa.max() + margin <= pb.min() or pb.max() + margin <= pa.min():
                    return False
        return True

    def fits(self, c, h, yaw, margin=0.08):
        cs = self._corners(c, h, yaw)
        if np.any(cs < self.lo + 0.02) or np.any(cs > self.hi - 0.02):
            return False
        return not any(self._overlap((c, h, yaw), r, margin) for r in self.rects)

    def claim(self, c, h, yaw):
        self.rects.append((np.asarray(c, float), np.asarray(h, float), yaw))


def _local(c, yaw, xyz):
    """World point of a furniture-local point xyz (x along the piece, z up) at c [2], yaw."""
    R = prim.yaw_rotation(yaw)
    return np.array([c[0], c[1], 0.0]) + R @ np.asarray(xyz, float)


def _box_local(b: _Builder, c, yaw, center_local, half, label):
    return b.add(prim.box(_local(c, yaw, center_local), half, yaw), label)


def _table(b: _Builder, rng, c, yaw, size=None):
    L, W = size if size is not None else (rng.uniform(1.0, 1.8), rng.uniform(0.6, 1.0))
    top_z, thick = rng.uniform(0.72, 0.77), rng.uniform(0.025, 0.045)
    leg_r = rng.uniform(0.015, 0.03)
    ti = _box_local(b, c, yaw, (0, 0, top_z - thick / 2), (L / 2, W / 2, thick / 2), "table_top")
    inset = 0.05 + leg_r
    for sx in (-1, 1):
        for sy in (-1, 1):
            p = _local(c, yaw, (sx * (L / 2 - inset), sy * (W / 2 - inset), 0.0))
            b.add_thin(prim.cylinder(p, p + [0, 0, top_z - thick], leg_r), "table_leg", "leg")
    z = top_z - thick / 2
    for e0, e1 in (((-1, -1), (1, -1)), ((1, -1), (1, 1)), ((1, 1), (-1, 1)), ((-1, 1), (-1, -1))):
        a = _local(c, yaw, (e0[0] * L / 2, e0[1] * W / 2, z))
        bb = _local(c, yaw, (e1[0] * L / 2, e1[1] * W / 2, z))
        b.thin.append(ThinStructure("table_edge", ti, a, bb, thick))
    return np.array([L / 2, W / 2])


def _chair(b: _Builder, rng, c, yaw):
    s, seat_z, thick = rng.uniform(0.40, 0.48), rng.uniform(0.43, 0.48), 0.04
    leg_r = rng.uniform(0.01, 0.016)
    _box_local(b, c, yaw, (0, 0, seat_z - thick / 2), (s / 2, s / 2, thick / 2), "chair_seat")
    inset = 0.02 + leg_r
    for sx in (-1, 1):
        for sy in (-1, 1):
            p = _local(c, yaw, (sx * (s / 2 - inset), sy * (s / 2 - inset), 0.0))
            b.add_thin(prim.cylinder(p, p + [0, 0, seat_z - thick], leg_r), "chair_leg", "leg")
    back_h, back_t = rng.uniform(0.35, 0.5), 0.03
    # backrest on the seat's -x edge; the chair faces +x
    _box_local(b, c, yaw, (-s / 2 + back_t / 2, 0, seat_z + back_h / 2), (back_t / 2, s / 2, back_h / 2), "chair_back")
    return np.array([s / 2, s / 2])


def _shelf(b: _Builder, rng, c, yaw, height_max):
    """Bookshelf; local x along the wall, +y away from the wall (its open front)."""
    W, D = rng.uniform(0.7, 1.2), rng.uniform(0.28, 0.4)
    H = min(rng.uniform(1.5, 2.1), height_max - 0.05)
    t = 0.02
    for sx in (-1, 1):
        _box_local(b, c, yaw, (sx * (W / 2 - t / 2), 0, H / 2), (t / 2, D / 2, H / 2), "shelf_side")
    inner = W / 2 - t
    _box_local(b, c, yaw, (0, -D / 2 + t / 2, H / 2), (inner, t / 2, H / 2), "shelf_back")
    n = int(rng.integers(3, 6))
    for k in range(n + 1):
        z = t / 2 + k * (H - t) / n
        _box_local(b, c, yaw, (0, t / 2, z), (inner, D / 2 - t / 2, t / 2), "shelf_board")
    return np.array([W / 2, D / 2])


def _sofa(b: _Builder, rng, c, yaw):
    """Sofa; local +y is its front (away from the wall)."""
    L, D, seat = rng.uniform(1.5, 2.2), rng.uniform(0.8, 0.95), rng.uniform(0.4, 0.45)
    back_t, back_h = 0.2, rng.uniform(0.35, 0.45)
    _box_local(b, c, yaw, (0, 0, seat / 2), (L / 2, D / 2, seat / 2), "sofa_base")
    _box_local(b, c, yaw, (0, -D / 2 + back_t / 2, seat + back_h / 2), (L / 2, back_t / 2, back_h / 2), "sofa_back")
    r = 0.09
    for sx in (-1, 1):
        x = sx * (L / 2 - r)
        a = _local(c, yaw, (x, D / 2 - r, seat + r))
        e = _local(c, yaw, (x, -D / 2 + back_t + r, seat + r))
        b.add(prim.capsule(a, e, r), "sofa_arm")
    return np.array([L / 2, D / 2])


def _cabinet(b: _Builder, rng, c, yaw):
    """A closed sideboard or chest of drawers against a wall."""
    W, D, H = rng.uniform(0.6, 1.2), rng.uniform(0.35, 0.5), rng.uniform(0.45, 1.1)
    _box_local(b, c, yaw, (0, 0, H / 2), (W / 2, D / 2, H / 2), "cabinet")
    return np.array([W / 2, D / 2])


def _bed(b: _Builder, rng, c, yaw):
    """Bed; local -y end is the headboard (against the wall)."""
    W, L = rng.choice([0.9, 1.4, 1.6]), rng.uniform(1.95, 2.1)
    frame_h, matt_h = rng.uniform(0.25, 0.35), rng.uniform(0.15, 0.22)
    head_t = 0.05
    _box_local(b, c, yaw, (0, head_t / 2, frame_h / 2), (W / 2, (L - head_t) / 2, frame_h / 2), "bed_frame")
    _box_local(b, c, yaw, (0, -L / 2 + head_t / 2, 0.5), (W / 2, head_t / 2, 0.5), "bed_head")
    _box_local(b, c, yaw, (0, head_t / 2 + 0.015, frame_h + matt_h / 2), (W / 2 - 0.03, (L - head_t) / 2 - 0.045, matt_h / 2), "mattress")
    r = 0.08
    z = frame_h + matt_h + r
    y = -L / 2 + head_t + 0.3
    b.add(prim.capsule(_local(c, yaw, (-W / 2 + 0.15, y, z)), _local(c, yaw, (W / 2 - 0.15, y, z)), r), "pillow")
    return np.array([W / 2, L / 2])


def _floor_lamp(b: _Builder, rng, c):
    base_r, pole_r = rng.uniform(0.12, 0.18), rng.uniform(0.008, 0.014)
    pole_top = rng.uniform(1.4, 1.7)
    shade_r, shade_h = rng.uniform(0.15, 0.22), rng.uniform(0.2, 0.3)
    p = np.array([c[0], c[1], 0.0])
    b.add(prim.cylinder(p, p + [0, 0, 0.03], base_r), "lamp_base")
    b.add_thin(prim.cylinder(p + [0, 0, 0.03], p + [0, 0, pole_top], pole_r), "lamp_pole", "lamp_pole")
    b.add(prim.cylinder(p + [0, 0, pole_top], p + [0, 0, pole_top + shade_h], shade_r), "lamp_shade")
    r = max(base_r, shade_r)
    return np.array([r, r])


def _plant(b: _Builder, rng, c):
    pot_r, pot_h = rng.uniform(0.12, 0.22), rng.uniform(0.25, 0.45)
    stem, leaf_r = rng.uniform(0.1, 0.4), rng.uniform(0.2, 0.35)
    p = np.array([c[0], c[1], 0.0])
    b.add(prim.cylinder(p, p + [0, 0, pot_h], pot_r), "plant_pot")
    b.add_thin(prim.cylinder(p + [0, 0, pot_h], p + [0, 0, pot_h + stem], 0.01), "plant_stem", "stem")
    b.add(prim.sphere(p + [0, 0, pot_h + stem + leaf_r], leaf_r), "plant_leaves")
    r = max(pot_r, leaf_r)
    return np.array([r, r])


def _wall(b: _Builder, axis: int, along: tuple[float, float], across: tuple[float, float], height: float, doors):
    """Wall box(es) along x (axis 0) or y (axis 1) from along[0] to along[1], occupying across
    in the other axis, with door openings (center along the wall, width, height)."""
    cuts = sorted(doors)
    s = along[0]
    pieces = []
    mid = 0.5 * (across[0] + across[1])
    for dc, dw, dh in cuts:
        d0, d1 = dc - dw / 2, dc + dw / 2
        zone_c, zone_h = np.array([dc, mid]), np.array([dw / 2 + 0.15, 0.9])
        b.door_zones.append((zone_c, zone_h) if axis == 0 else (zone_c[::-1], zone_h[::-1]))
        c3 = np.array([zone_c[0], zone_c[1], 0.0]) if axis == 0 else np.array([zone_c[1], zone_c[0], 0.0])
        n3 = np.array([0.0, 1.0, 0.0]) if axis == 0 else np.array([1.0, 0.0, 0.0])
        b.doors.append(Door(c3, n3, float(dw), float(dh), float(across[1] - across[0])))
        if d0 > s:
            pieces.append((s, d0, 0.0, height))
        pieces.append((d0, d1, dh, height))
        s = d1
    if along[1] > s:
        pieces.append((s, along[1], 0.0, height))
    for s0, s1, z0, z1 in pieces:
        lo = [0.0, 0.0, z0]
        hi = [0.0, 0.0, z1]
        lo[axis], hi[axis] = s0, s1
        lo[1 - axis], hi[1 - axis] = across
        lo, hi = np.array(lo), np.array(hi)
        b.add(prim.box((lo + hi) / 2, (hi - lo) / 2), "wall" if z0 == 0 else "lintel")


def _door(rng, lo, hi, width=None):
    w = width if width is not None else rng.uniform(0.9, 1.2)
    return (rng.uniform(lo + 0.15 + w / 2, hi - 0.15 - w / 2), w, rng.uniform(2.0, 2.1))


def _shell(b: _Builder, W, D, H, has_ceiling, outer_doors):
    """Floor, optional ceiling and exterior walls around the interior [0,W] x [0,D]."""
    t, s = WALL_THICKNESS_M, SLAB_THICKNESS_M
    b.add(prim.box(((W) / 2, D / 2, -s / 2), (W / 2 + t, D / 2 + t, s / 2)), "floor")
    if has_ceiling:
        b.add(prim.box((W / 2, D / 2, H + s / 2), (W / 2 + t, D / 2 + t, s / 2)), "ceiling")
    _wall(b, 0, (-t, W + t), (-t, 0.0), H, outer_doors.get("south", []))
    _wall(b, 0, (-t, W + t), (D, D + t), H, outer_doors.get("north", []))
    _wall(b, 1, (0.0, D), (-t, 0.0), H, outer_doors.get("west", []))
    _wall(b, 1, (0.0, D), (W, W + t), H, outer_doors.get("east", []))


def _against_wall(rng, lo, hi, half, gap=0.02):
    """Center and yaw for a piece whose local -y side backs onto a random wall of [lo, hi]."""
    side = int(rng.integers(4))
    hx, hy = half
    if side == 0:  # south wall, front faces +y
        return np.array([rng.uniform(lo[0] + hx, hi[0] - hx), lo[1] + gap + hy]), 0.0
    if side == 1:  # north wall
        return np.array([rng.uniform(lo[0] + hx, hi[0] - hx), hi[1] - gap - hy]), math.pi
    if side == 2:  # west wall, front faces +x
        return np.array([lo[0] + gap + hy, rng.uniform(lo[1] + hx, hi[1] - hx)]), -math.pi / 2
    return np.array([hi[0] - gap - hy, rng.uniform(lo[1] + hx, hi[1] - hx)]), math.pi / 2


def _try_place(b: _Builder, placer: _Placer, rng, make, half_guess, wall: bool, tries=30):
    """Sample poses until the piece's footprint fits, then build it with the same rng draws."""
    for _ in range(tries):
        lo, hi = placer.lo, placer.hi
        if np.any(hi - lo < 2 * np.max(half_guess) + 0.1):
            return None
        if wall:
            c, yaw = _against_wall(rng, lo, hi, half_guess)
        else:
            c = lo + half_guess.max() + rng.random(2) * (hi - lo - 2 * half_guess.max())
            yaw = float(rng.uniform(-math.pi, math.pi))
        if placer.fits(c, half_guess, yaw):
            sub = np.random.default_rng(rng.integers(2**63))
            n0 = len(b.kinds)
            half = make(sub, c, yaw)
            if np.any(half > half_guess + 1e-9):  # built bigger than reserved: undo
                del b.kinds[n0:], b.params[n0:], b.labels[n0:]
                b.thin = [t for t in b.thin if t.primitive < n0]
                continue
            placer.claim(c, half_guess, yaw)
            return half
    return None


def _furnish(b: _Builder, rng, lo, hi, H, has_ceiling, style: str):
    """Furniture and thin structure in one room's floor rectangle [lo, hi]."""
    placer = _Placer(lo, hi)
    for zc, zh in b.door_zones:
        placer.claim(zc, zh, 0.0)
    area = float(np.prod(hi - lo))
    if style == "bedroom":
        _try_place(b, placer, rng, lambda r, c, y: _bed(b, r, c, y), np.array([0.8, 1.05]), wall=True)
    if style == "living" or (style == "room" and rng.random() < 0.7):
        _try_place(b, placer, rng, lambda r, c, y: _sofa(b, r, c, y), np.array([1.1, 0.48]), wall=True)
    _try_place(b, placer, rng, lambda r, c, y: _cabinet(b, r, c, y), np.array([0.6, 0.25]), wall=True)
    n_shelves = 1 + int(area > 15)
    for _ in range(n_shelves):
        _try_place(b, placer, rng, lambda r, c, y: _shelf(b, r, c, y, H), np.array([0.6, 0.2]), wall=True)
    if style in ("living", "dining", "room"):
        table_half = _try_place(b, placer, rng, lambda r, c, y: _table(b, r, c, y), np.array([0.9, 0.5]), wall=False)
        if table_half is not None:
            # chairs beside the table, facing it
            c_t, _, yaw_t = placer.rects[-1]
            R = prim.yaw_rotation(yaw_t)[:2, :2]
            for side in rng.permutation([(0, -1), (0, 1), (-1, 0), (1, 0)])[: int(rng.integers(1, 4))]:
                off = np.array(side) * (table_half + 0.3)
                c = c_t + R @ off
                yaw = yaw_t + math.atan2(-side[1], -side[0])
                h = np.array([0.25, 0.25])
                if placer.fits(c, h, yaw, margin=0.03):
                    _chair(b, np.random.default_rng(rng.integers(2**63)), c, yaw)
                    placer.claim(c, h, yaw)
    for _ in range(int(rng.integers(0, 2))):
        _try_place(b, placer, rng, lambda r, c, y: _chair(b, r, c, y), np.array([0.25, 0.25]), wall=False)
    _try_place(b, placer, rng, lambda r, c, y: _floor_lamp(b, r, c), np.array([0.22, 0.22]), wall=False)
    for _ in range(int(rng.integers(1, 3))):
        _try_place(b, placer, rng, lambda r, c, y: _plant(b, r, c), np.array([0.36, 0.36]), wall=False)
    _thin_structures(b, placer, rng, lo, hi, H, has_ceiling)


def _axis_points(a, b, skip_end_m: float = 0.0, step_m: float = 0.01):
    """Points [K,3] along a -> b, leaving out the last skip_end_m (where it meets a wall)."""
    L = float(np.linalg.norm(b - a))
    s = np.arange(0.0, max(L - skip_end_m, 0.0) + 1e-9, step_m) / max(L, 1e-12)
    return a + s[:, None] * (b - a)


def _guy_wire(b: _Builder, rng, foot, pole_r, top, lo, hi):
    """A slanted wire (capsule, 1-1.6 cm) from high on the pole down to the floor, 1 mm off the
    pole and resting on the floor; left out when it would touch anything else."""
    for _ in range(10):
        ang = rng.uniform(-math.pi, math.pi)
        u = np.array([math.cos(ang), math.sin(ang), 0.0])
        r = rng.uniform(0.005, 0.008)
        z0, reach = rng.uniform(1.5, min(2.0, top - 0.2)), rng.uniform(0.8, 1.4)
        a = foot + u * (pole_r + r + 0.001) + [0, 0, z0]
        e = foot + u * (pole_r + r + 0.001 + reach) + [0, 0, r]
        if np.any(e[:2] < lo + 0.3) or np.any(e[:2] > hi - 0.3):
            continue
        # clear of everything but the pole (near a) and the floor (near e) by a margin
        if b.clearance(_axis_points(a + 0.05 * (e - a) / np.linalg.norm(e - a), e + [0, 0, 0.05], step_m=0.02)).min() < r + 0.02:
            continue
        b.add_thin(prim.capsule(a, e, r), "guy_wire", "cable")
        return


def _thin_structures(b: _Builder, placer: _Placer, rng, lo, hi, H, has_ceiling):
    """A floor-to-ceiling pole with a cable to the nearest wall, and a hanging lamp, each kept
    clear of everything built before (else left out)."""
    top = H if has_ceiling else rng.uniform(1.9, 2.3)
    pole_r = rng.uniform(0.01, 0.015)
    for _ in range(30):
        c = lo + 0.4 + rng.random(2) * (hi - lo - 0.8)
        p = np.array([c[0], c[1], 0.0])
        if not placer.fits(c, np.array([0.05, 0.05]), 0.0, margin=0.3):
            continue
        if b.clearance(_axis_points(p + [0, 0, 0.15], p + [0, 0, top - 0.15], step_m=0.05)).min() < pole_r + 0.1:
            continue
        # cable to the nearest wall, perpendicular to it (flush with the wall face), 1 mm off the pole
        d = np.array([c[0] - lo[0], hi[0] - c[0], c[1] - lo[1], hi[1] - c[1]])
        k = int(np.argmin(d))
        axis, sgn = (0, -1.0) if k == 0 else (0, 1.0) if k == 1 else (1, -1.0) if k == 2 else (1, 1.0)
        z = rng.uniform(1.1, min(2.1, top - 0.1))
        cable_r = rng.uniform(0.005, 0.01)
        a = np.array([c[0], c[1], z])
        a[axis] += sgn * (pole_r + 0.001)
        e = a.copy()
        e[axis] = lo[axis] if sgn < 0 else hi[axis]
        if b.clearance(_axis_points(a, e, skip_end_m=0.05)).min() < cable_r + 0.02:
            continue
        b.add_thin(prim.cylinder(p, p + [0, 0, top], pole_r), "pole", "pole")
        b.add_thin(prim.cylinder(a, e, cable_r), "cable", "cable")
        placer.claim(c, np.array([pole_r, pole_r]), 0.0)
        _guy_wire(b, rng, p, pole_r, top, lo, hi)
        break
    if not has_ceiling:
        return
    for _ in range(30):
        c = lo + 0.5 + rng.random(2) * (hi - lo - 1.0)
        shade_r, bottom = rng.uniform(0.12, 0.22), rng.uniform(1.7, min(2.1, H - 0.4))
        cable_r = rng.uniform(0.004, 0.008)
        center = np.array([c[0], c[1], bottom + shade_r])
        top_pt = center + [0, 0, shade_r]
        if b.clearance(center[None])[0] < shade_r + 0.1:
            continue
        if b.clearance(_axis_points(top_pt, np.array([c[0], c[1], H]), skip_end_m=0.15)).min() < cable_r + 0.1:
            continue
        b.add(prim.sphere(center, shade_r), "hanging_lamp")
        b.add_thin(prim.cylinder(top_pt, np.array([c[0], c[1], H]), cable_r), "lamp_cable", "lamp_cable")
        break


def _room_scene(b: _Builder, rng, has_ceiling: bool, furnish: bool):
    W, D, H = rng.uniform(4.5, 7.5), rng.uniform(4.0, 6.0), rng.uniform(2.5, 3.0)
    doors = {"south": [_door(rng, 0.0, W)]}
    if rng.random() < 0.5:
        doors["east"] = [_door(rng, 0.0, D)]
    _shell(b, W, D, H, has_ceiling, doors)
    rooms = [(np.array([0.0, 0.0]), np.array([W, D]))]
    if furnish:
        _furnish(b, rng, rooms[0][0], rooms[0][1], H, has_ceiling, "room")
    return rooms, H


def _apartment_scene(b: _Builder, rng, has_ceiling: bool, furnish: bool):
    """A corridor along the south side and 2-3 rooms north of it, doors between them."""
    n_rooms = int(rng.integers(2, 4))
    widths = rng.uniform(3.5, 5.0, size=n_rooms)
    t = WALL_THICKNESS_M
    W = float(widths.sum() + t * (n_rooms - 1))
    corridor, depth = rng.uniform(1.4, 1.9), rng.uniform(3.8, 5.0)
    D = corridor + t + depth
    H = rng.uniform(2.5, 2.9)
    _shell(b, W, D, H, has_ceiling, {"south": [_door(rng, 0.0, min(W, 3.0))]})
    x = 0.0
    corridor_doors, rooms = [], [(np.array([0.0, 0.0]), np.array([W, corridor]))]
    for i, w in enumerate(widths):
        corridor_doors.append(_door(rng, x, x + w))
        rooms.append((np.array([x, corridor + t]), np.array([x + w, D])))
        if i < n_rooms - 1:
            _wall(b, 1, (corridor + t, D), (x + w, x + w + t), H, [_door(rng, corridor + t, D)] if rng.random() < 0.6 else [])
        x += w + t
    _wall(b, 0, (0.0, W), (corridor, corridor + t), H, corridor_doors)
    if furnish:
        styles = ["living", "bedroom", "dining"]
        for i, (lo, hi) in enumerate(rooms[1:]):
            _furnish(b, rng, lo, hi, H, has_ceiling, styles[i % 3])
        placer = _Placer(*rooms[0])
        for zc, zh in b.door_zones:
            placer.claim(zc, zh, 0.0)
        _try_place(b, placer, rng, lambda r, c, y: _plant(b, r, c), np.array([0.36, 0.36]), wall=False)
        _thin_structures(b, placer, rng, rooms[0][0], rooms[0][1], H, has_ceiling)
    return rooms, H


def make_scene(seed: int, kind: str = "room", *, ceiling: bool = True, furnish: bool = True) -> Scene:
    """A procedural indoor scene, identical for identical arguments.

    kind: "room" (one furnished room, 4.5-7.5 x 4-6 m, doors to the outside) or "apartment"
    (a corridor and 2-3 furnished rooms with doors between them). ceiling: add a ceiling slab
    (and ceiling-hung lamps). furnish: add furniture and thin structure (else an empty shell).
    """
    if kind not in SCENE_KINDS:
        raise ValueError(f"scene kind must be one of {SCENE_KINDS}, got {kind!r}")
    rng = np.random.default_rng(seed)
    b = _Builder()
    rooms, H = (_room_scene if kind == "room" else _apartment_scene)(b, rng, ceiling, furnish)
    return Scene(
        kinds=np.array(b.kinds, dtype=np.int64),
        params=np.array(b.params),
        labels=b.labels,
        thin_structures=b.thin,
        rooms=rooms,
        doors=b.doors,
        ceiling_height_m=float(H),
        has_ceiling=ceiling,
        seed=int(seed),
        kind=kind,
    )


__all__ = ["Door", "Scene", "ThinStructure", "SCENE_KINDS", "make_scene"]
