"""Room geometry: an axis-aligned room box, furniture-like boxes inside it, and lights.

World frame: metres, **z up** (gravity along -z), the room spans ``[0, Lx] x [0, Ly] x [0, Lz]``
with the floor at z = 0. Objects are boxes with a yaw (rotation about +z); tables are a slab on
four legs, cabinets stand against walls, crates sit on the floor, small items sit on top of other
objects. Everything is a box because a ray/box test is exact and cheap, so depth is exact too.

Faces: box ``b`` has faces ``6 b + 2 k + s`` for axis ``k`` (0 = x, 1 = y, 2 = z, in the box's own
frame) and side ``s`` (0 = the ``-half`` plane, 1 = the ``+half`` plane). Each face has a frame
``(P0, U, V, N)``: ``N`` is the unit normal towards the side it is seen from (inwards for the
room, outwards for objects), ``(U, V)`` span the face with ``U x V = -N`` so a texture reads
unmirrored when viewed, and ``V`` points down on vertical faces so printed text is upright.
A point ``P`` on the face has texture coordinates ``u = (P - P0) . U`` in ``[0, size_u]`` and
``v = (P - P0) . V`` in ``[0, size_v]`` (metres).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

_UP = np.array([0.0, 0.0, 1.0])


def rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class Box:
    """A box of half-extents ``half`` (m) centred at ``centre`` (world, m), rotated by ``yaw`` (rad).

    ``materials`` names a texture kind per face ``2k + s`` (see module doc); ``hidden`` lists faces
    that can never be seen (resting on the floor / another box), which then get a tiny texture.
    ``inside`` marks the room box, seen from within.
    """
    centre: np.ndarray
    half: np.ndarray
    yaw: float = 0.0
    materials: tuple[str, ...] = ("painted",) * 6
    hidden: tuple[int, ...] = ()
    inside: bool = False
    density: float = 200.0  # texels per metre for this box's textures
    name: str = ""

    @property
    def rotation(self) -> np.ndarray:
        return rot_z(self.yaw)

    def footprint(self) -> np.ndarray:
        """(4, 2) floor-plan corners (world x, y) of the box."""
        hx, hy = self.half[0], self.half[1]
        local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
        r = self.rotation[:2, :2]
        return local @ r.T + self.centre[:2]

    def corners(self) -> np.ndarray:
        """(8, 3) world corners."""
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
        return (signs * self.half) @ self.rotation.T + self.centre

    def distance(self, p: np.ndarray) -> np.ndarray:
        """Euclidean distance (m) from world points ``p`` (..., 3) to the solid box (0 inside)."""
        local = (np.asarray(p, float) - self.centre) @ self.rotation
        d = np.maximum(np.abs(local) - self.half, 0.0)
        return np.linalg.norm(d, axis=-1)

    def face_frames(self) -> list[dict]:
        """Frames of the six faces: dicts with P0, U, V, N (world, unit) and size_u, size_v (m)."""
        r = self.rotation
        out = []
        for k in range(3):
            for s in range(2):
                sign = -1.0 if s == 0 else 1.0
                n_local = np.zeros(3)
                n_local[k] = -sign if self.inside else sign
                n = r @ n_local
                if k == 2:
                    u = r[:, 0].copy()
                else:
                    u = np.cross(_UP, n)
                v = np.cross(u, n)
                centre = self.centre + r @ (np.eye(3)[k] * sign * self.half[k])
                # extents along U and V: U and V are (rotated) box axes
                size_u = 2 * float(np.abs(r.T @ u) @ self.half)
                size_v = 2 * float(np.abs(r.T @ v) @ self.half)
                p0 = centre - u * size_u / 2 - v * size_v / 2
                out.append(dict(P0=p0, U=u, V=v, N=n, size_u=size_u, size_v=size_v))
        return out


@dataclass
class Light:
    """A point light at ``position`` (world, m) with RGB ``intensity`` (unitless, ~1 = bright)."""
    position: np.ndarray
    intensity: np.ndarray


@dataclass
class Layout:
    """Everything geometric about a room. ``boxes[0]`` is the room itself (``inside=True``)."""
    size: np.ndarray  # (Lx, Ly, Lz) metres
    boxes: list[Box]
    lights: list[Light]
    ambient: float
    meta: dict = field(default_factory=dict)

    @property
    def objects(self) -> list[Box]:
        return self.boxes[1:]


class _FloorPlan:
    """A 2-cm occupancy grid of the floor so new floor objects do not intersect earlier ones."""

    def __init__(self, size_xy, cell=0.02):
        self.cell = cell
        self.grid = np.zeros((int(np.ceil(size_xy[1] / cell)) + 1, int(np.ceil(size_xy[0] / cell)) + 1), np.uint8)

    def _mask(self, poly):
        m = np.zeros_like(self.grid)
        cv2.fillConvexPoly(m, np.round(poly / self.cell).astype(np.int32), 1)
        return m

    def free(self, poly) -> bool:
        return not np.any(self._mask(poly) & self.grid)

    def add(self, poly) -> None:
        self.grid |= self._mask(poly)


def _inflate(poly: np.ndarray, margin: float) -> np.ndarray:
    c = poly.mean(0)
    d = poly - c
    n = np.linalg.norm(d, axis=1, keepdims=True)
    return c + d * (n + margin * 1.42) / n


def _inside_room(poly, size, margin=0.0) -> bool:
    return bool(np.all(poly >= margin) and np.all(poly[:, 0] <= size[0] - margin) and np.all(poly[:, 1] <= size[1] - margin))


def build_layout(rng: np.random.Generator) -> Layout:
    """Draw a random room: size, 5-12 furniture objects (some stacked), 1-3 lights."""
    size = np.array([rng.uniform(4.0, 7.0), rng.uniform(3.0, 6.0), rng.uniform(2.4, 3.0)])
    room = Box(centre=size / 2, half=size / 2, inside=True, name="room", density=128.0,
               materials=("wall", "wall", "wall", "wall",
                          str(rng.choice(["planks", "tiles", "carpet", "marble"])), "ceiling"))
    boxes = [room]
    plan = _FloorPlan(size[:2])
    supports: list[Box] = []  # boxes whose top can carry an item
    on_top: dict[int, list] = {}  # id(support) -> [(centre_xy, radius)] of items already on it
    n_objects = int(rng.integers(5, 13))
    placed = 0
    attempts = 0
    while placed < n_objects and attempts < 200:
        attempts += 1
        r = rng.random()
        if r < 0.22 and supports:
            sup = supports[int(rng.integers(len(supports)))]
            new = _item_on(rng, sup, on_top.setdefault(id(sup), []))
            if new is None:
                continue
            parts = [new]
        elif r < 0.45:
            parts = _table(rng, size, plan)
        elif r < 0.65:
            parts = _cabinet(rng, size, plan)
        elif r < 0.9:
            parts = _crate(rng, size, plan)
        else:
            parts = _bench(rng, size, plan)
        if not parts:
            continue
        boxes.extend(parts)
        supports.append(parts[0])  # tables: the top slab (first part) carries items
        placed += 1
    # lights just under the ceiling, spread over the room
    lights = []
    for _ in range(int(rng.integers(1, 4))):
        pos = np.array([rng.uniform(0.2, 0.8) * size[0], rng.uniform(0.2, 0.8) * size[1], size[2] - rng.uniform(0.2, 0.5)])
        warm = rng.uniform(-0.08, 0.08)
        lights.append(Light(pos, rng.uniform(0.7, 1.1) * np.array([1 + warm, 1.0, 1 - warm])))
    return Layout(size=size, boxes=boxes, lights=lights, ambient=float(rng.uniform(0.3, 0.45)))


def _place_floor(rng, size, plan, half_xy, against_wall=False, margin=0.12):
    """Random floor position/yaw for a footprint of half-extents ``half_xy``; None if no room left."""
    for _ in range(60):
        if against_wall:
            wall = int(rng.integers(4))
            yaw = [0.0, np.pi / 2, np.pi, -np.pi / 2][wall]  # local -y faces the wall
            hx, hy = half_xy
            gap = 0.01
            if wall == 0:    # wall y = 0, front looks +y
                c = [rng.uniform(hx, size[0] - hx), hy + gap]
            elif wall == 1:  # wall x = Lx
                c = [size[0] - hy - gap, rng.uniform(hx, size[1] - hx)]
            elif wall == 2:  # wall y = Ly
                c = [rng.uniform(hx, size[0] - hx), size[1] - hy - gap]
            else:            # wall x = 0
                c = [hy + gap, rng.uniform(hx, size[1] - hx)]
            c = np.array(c)
        else:
            yaw = rng.uniform(-np.pi, np.pi) if rng.random() < 0.6 else float(rng.integers(4)) * np.pi / 2 + rng.normal(0, 0.05)
            c = np.array([rng.uniform(0.3, size[0] - 0.3), rng.uniform(0.3, size[1] - 0.3)])
        probe = Box(centre=np.array([c[0], c[1], 0.0]), half=np.array([half_xy[0], half_xy[1], 1.0]), yaw=yaw)
        poly = probe.footprint()
        if not _inside_room(poly, size, 0.005):
            continue
        grown = _inflate(poly, margin)
        if plan.free(grown):
            plan.add(grown)
            return c, yaw
    return None


def _table(rng, size, plan):
    w, d = rng.uniform(0.7, 1.8), rng.uniform(0.5, 1.0)
    height, thick = rng.uniform(0.7, 0.78), rng.uniform(0.03, 0.06)
    spot = _place_floor(rng, size, plan, (w / 2, d / 2))
    if spot is None:
        return []
    c, yaw = spot
    top_mat = str(rng.choice(["wood", "marble", "painted"]))
    top = Box(np.array([c[0], c[1], height - thick / 2]), np.array([w / 2, d / 2, thick / 2]), yaw,
              (top_mat,) * 6, name="table_top")
    leg = rng.uniform(0.025, 0.045)
    inset = rng.uniform(0.03, 0.1)
    leg_mat = str(rng.choice(["wood", "painted"]))
    r = rot_z(yaw)
    parts = [top]
    for sx in (-1, 1):
        for sy in (-1, 1):
            off = r @ np.array([sx * (w / 2 - inset - leg), sy * (d / 2 - inset - leg), 0.0])
            parts.append(Box(np.array([c[0] + off[0], c[1] + off[1], (height - thick) / 2]),
                             np.array([leg, leg, (height - thick) / 2]), yaw, (leg_mat,) * 6,
                             hidden=(4, 5), density=300.0, name="table_leg"))
    return parts


def _cabinet(rng, size, plan):
    w, d, h = rng.uniform(0.5, 1.6), rng.uniform(0.3, 0.6), rng.uniform(0.8, 2.0)
    spot = _place_floor(rng, size, plan, (w / 2, d / 2), against_wall=True, margin=0.05)
    if spot is None:
        return []
    c, yaw = spot
    body = str(rng.choice(["wood", "painted"]))
    front = str(rng.choice(["books", "painted", "wood", "cardboard"]))
    # face 2 = local -y (against the wall), face 3 = local +y (front, into the room)
    mats = (body, body, body, front, body, body)
    return [Box(np.array([c[0], c[1], h / 2]), np.array([w / 2, d / 2, h / 2]), yaw, mats,
                hidden=(2, 4), name="cabinet")]


def _crate(rng, size, plan):
    half = rng.uniform(0.12, 0.35, 3)
    spot = _place_floor(rng, size, plan, (half[0], half[1]))
    if spot is None:
        return []
    c, yaw = spot
    mat = str(rng.choice(["cardboard", "wood", "painted"]))
    return [Box(np.array([c[0], c[1], half[2]]), half, yaw, (mat,) * 6, hidden=(4,), name="crate")]


def _bench(rng, size, plan):
    half = np.array([rng.uniform(0.5, 1.0), rng.uniform(0.2, 0.5), rng.uniform(0.15, 0.25)])
    spot = _place_floor(rng, size, plan, (half[0], half[1]))
    if spot is None:
        return []
    c, yaw = spot
    mat = str(rng.choice(["carpet", "painted", "wood"]))
    return [Box(np.array([c[0], c[1], half[2]]), half, yaw, (mat,) * 6, hidden=(4,), name="bench")]


def _item_on(rng, support: Box, neighbours: list):
    """A small box resting on top of ``support``, fully within its top face and clear of the other
    items there (bounding circles in ``neighbours``, updated); None if it won't fit."""
    sup_half = support.half
    half = np.array([rng.uniform(0.05, 0.2), rng.uniform(0.05, 0.2), rng.uniform(0.04, 0.2)])
    if support.centre[2] + sup_half[2] + 2 * half[2] > 1.15:  # keep stacks below camera height
        half[2] = max((1.15 - support.centre[2] - sup_half[2]) / 2, 0.0)
        if half[2] < 0.03:
            return None
    for _ in range(20):
        yaw = support.yaw + rng.uniform(-np.pi, np.pi)
        off = np.array([rng.uniform(-1, 1) * sup_half[0], rng.uniform(-1, 1) * sup_half[1], 0.0])
        centre = support.centre + support.rotation @ off
        centre[2] = support.centre[2] + sup_half[2] + half[2]
        item = Box(centre, half, yaw, (str(rng.choice(["cardboard", "painted", "books", "marble"])),) * 6,
                   hidden=(4,), density=300.0, name="item")
        local = (item.footprint() - support.centre[:2]) @ support.rotation[:2, :2]
        radius = float(np.linalg.norm(half[:2]))
        clear = all(np.linalg.norm(centre[:2] - c) > radius + r + 0.01 for c, r in neighbours)
        if clear and np.all(np.abs(local) <= sup_half[:2] - 0.01):
            neighbours.append((centre[:2].copy(), radius))
            return item
    return None
