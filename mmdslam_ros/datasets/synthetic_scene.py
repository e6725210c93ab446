"""Atlanta-world room geometry and vectorised ray casting for the synthetic dataset.

The world frame is z-up, metres. A room is a convex polygon of vertical walls whose
headings come from a few horizontal directions that are not all orthogonal (the Atlanta
World of paper §I/§III-B: one vertical and several horizontal dominant directions),
closed by a floor at z = 0 and a ceiling at z = height. Boxes stand on the floor (or on
each other) and are rotated in yaw to a wall heading. Every surface carries 2D
coordinates (s, t) in metres from which its texture is evaluated.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mmdslam_ros.datasets.synthetic_texture import (
    Band,
    Blobs,
    Checker,
    Fill,
    Grid,
    Noise,
    Rect,
    Texture,
)

# Direction of the (view-independent) key light; Lambert shading with an ambient term
# separates walls of different headings in the image.
_LIGHT = np.array([0.35, 0.55, 0.76]) / np.linalg.norm([0.35, 0.55, 0.76])
_EPS = 1e-9


@dataclass
class Surface:
    """A textured planar patch: point p has coordinates s = (p-o).a_s, t = (p-o).a_t."""

    origin: np.ndarray               # [3]
    axis_s: np.ndarray               # [3] unit, in the plane
    axis_t: np.ndarray               # [3] unit, in the plane
    normal: np.ndarray               # [3] unit, facing the visible side
    texture: Texture

    @property
    def shade(self) -> float:
        """Return the Lambert shading factor of this surface (0.55..1)."""
        return 0.78 + 0.22 * float(self.normal @ _LIGHT)

    def coords(self, p: np.ndarray) -> tuple:
        """Return surface coordinates (s [N], t [N]) of world points p [N, 3]."""
        d = p - self.origin
        return d @ self.axis_s, d @ self.axis_t


@dataclass
class Box:
    """A box standing with its base at height z0, rotated by `yaw` about world z."""

    center: np.ndarray               # [2] xy of the base centre
    half: np.ndarray                 # [2] half extents along the box's local x, y
    height: float
    yaw: float                       # rad
    z0: float = 0.0
    textures: list = field(default_factory=list)   # 5 textures: +x, -x, +y, -y, top

    @property
    def R(self) -> np.ndarray:  # noqa: N802 - rotation matrix
        """Return the box-to-world rotation [3, 3]."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def corners(self) -> np.ndarray:
        """Return the 8 corners [8, 3] in world coordinates (bottom four first)."""
        hx, hy = self.half
        xy = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
        local = np.concatenate([np.c_[xy, np.zeros(4)], np.c_[xy, np.full(4, self.height)]])
        return local @ self.R.T + np.array([self.center[0], self.center[1], self.z0])

    def edges(self) -> np.ndarray:
        """Return the 12 edges [12, 2, 3] in world coordinates."""
        c = self.corners()
        idx = [(i, (i + 1) % 4) for i in range(4)]
        pairs = idx + [(a + 4, b + 4) for a, b in idx] + [(i, i + 4) for i in range(4)]
        return np.stack([np.stack([c[a], c[b]]) for a, b in pairs])

    def face_surfaces(self) -> list:
        """Return the 5 visible faces as Surfaces (+x, -x, +y, -y, top)."""
        R, hx, hy, h = self.R, self.half[0], self.half[1], self.height
        base = np.array([self.center[0], self.center[1], self.z0])
        z = np.array([0.0, 0.0, 1.0])
        out = []
        for k, (axis, sign, half) in enumerate([(0, 1, hx), (0, -1, hx), (1, 1, hy),
                                                 (1, -1, hy)]):
            n = sign * R[:, axis]
            a_s = np.cross(z, n)
            other = hy if axis == 0 else hx
            origin = base + half * n - other * a_s
            out.append(Surface(origin, a_s, z, n, self.textures[k]))
        top = base + np.array([0.0, 0.0, h]) - hx * R[:, 0] - hy * R[:, 1]
        out.append(Surface(top, R[:, 0], R[:, 1], z, self.textures[4]))
        return out


@dataclass
class Room:
    """A convex polygonal room: wall k is the plane n_k . p = offset_k (n_k outward)."""

    normal_angles: np.ndarray        # [W] rad, increasing, outward wall normals
    offsets: np.ndarray              # [W] m, distance of each wall from the origin
    height: float                    # ceiling height (m)

    @property
    def normals(self) -> np.ndarray:
        """Return outward wall normals [W, 3]."""
        a = self.normal_angles
        return np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)

    def vertices(self) -> np.ndarray:
        """Return floor-plan corners [W, 2]; corner k joins wall k-1 and wall k."""
        n, d = self.normals[:, :2], self.offsets
        out = []
        for k in range(len(d)):
            A = np.stack([n[k - 1], n[k]])
            out.append(np.linalg.solve(A, np.array([d[k - 1], d[k]])))
        return np.array(out)

    def wall_lengths(self) -> np.ndarray:
        """Return the length [W] of each wall."""
        v = self.vertices()
        return np.linalg.norm(np.roll(v, -1, axis=0) - v, axis=1)

    def contains(self, xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Return whether floor points xy [N, 2] lie inside, `margin` m from every wall."""
        return np.all(xy @ self.normals[:, :2].T <= self.offsets - margin, axis=1)


@dataclass
class Scene:
    """A room, its boxes and every textured surface, with ray casting."""

    name: str
    room: Room
    wall_textures: list              # [W] Texture
    floor_texture: Texture
    ceiling_texture: Texture
    boxes: list                      # [B] Box
    dominant_directions: np.ndarray  # [K, 3] vertical first, then horizontal
    surfaces: list = field(init=False)

    def __post_init__(self):
        room = self.room
        v = room.vertices()
        v_next = np.roll(v, -1, axis=0)
        z = np.array([0.0, 0.0, 1.0])
        surfaces = [
            Surface(np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), z,
                    self.floor_texture),
            Surface(np.array([0, 0, room.height]), np.array([1.0, 0, 0]),
                    np.array([0, 1.0, 0]), -z, self.ceiling_texture),
        ]
        for k in range(len(v)):
            a_s = np.r_[v_next[k] - v[k], 0.0]
            a_s /= np.linalg.norm(a_s)
            surfaces.append(Surface(np.r_[v[k], 0.0], a_s, z, -room.normals[k],
                                    self.wall_textures[k]))
        for box in self.boxes:
            surfaces.extend(box.face_surfaces())
        self.surfaces = surfaces

    @property
    def first_box_surface(self) -> int:
        """Return the index of the first box face in `surfaces`."""
        return 2 + len(self.room.offsets)

    def cast(self, origin: np.ndarray, dirs: np.ndarray, box_rays=None) -> tuple:
        """Intersect rays o + t d with the scene and keep the nearest hit.

        Args:
            origin: [3] ray origin (camera centre, world).
            dirs: [N, 3] ray directions (world); not normalised, so t is in their units.
            box_rays: optional list, one entry per box: indices of the rays that may hit
                it (e.g. its image bounding box), or None to test every ray.

        Returns:
            (t [N] ray parameter of the nearest hit, inf where none; surface index [N]).
        """
        room = self.room
        n = dirs.shape[0]
        dz = dirs[:, 2]
        t_best = np.full(n, np.inf)
        sid = np.full(n, -1, dtype=np.int64)
        with np.errstate(divide='ignore', invalid='ignore'):
            t_floor = np.where(dz < -_EPS, -origin[2] / dz, np.inf)
            t_ceil = np.where(dz > _EPS, (room.height - origin[2]) / dz, np.inf)
            _keep_nearer(t_best, sid, t_floor, 0)
            _keep_nearer(t_best, sid, t_ceil, 1)
            k, t_wall = self._cast_walls(origin, dirs)
            _keep_nearer(t_best, sid, t_wall, 2 + k)
            first = self.first_box_surface
            for b, box in enumerate(self.boxes):
                rays = None if box_rays is None else box_rays[b]
                if rays is None:
                    t_box, face = _cast_box(box, origin, dirs)
                    _keep_nearer(t_best, sid, t_box, first + 5 * b + face)
                elif len(rays):
                    t_box, face = _cast_box(box, origin, dirs[rays])
                    closer = t_box < t_best[rays]
                    t_best[rays[closer]] = t_box[closer]
                    sid[rays[closer]] = first + 5 * b + face[closer]
        return t_best, sid

    def _cast_walls(self, origin: np.ndarray, dirs: np.ndarray) -> tuple:
        """Return (wall index [N], ray parameter [N]) of the wall each ray leaves through."""
        room = self.room
        normals = room.normals
        num = room.offsets - normals @ origin                          # [W]
        if not np.all(num > 0):
            raise ValueError(f'ray origin {origin} is outside the room')
        # From inside a convex room, the wall a ray leaves through is fixed by its
        # azimuth: walls split the circle around the origin into angular sectors.
        v = room.vertices() - origin[:2]
        theta_v = np.arctan2(v[:, 1], v[:, 0])
        rel_v = np.mod(theta_v - theta_v[0], 2 * np.pi)
        rel = np.mod(np.arctan2(dirs[:, 1], dirs[:, 0]) - theta_v[0], 2 * np.pi)
        k = np.clip(np.searchsorted(rel_v, rel, side='right') - 1, 0, len(num) - 1)
        denom = dirs[:, 0] * normals[k, 0] + dirs[:, 1] * normals[k, 1]
        t = np.where(denom > _EPS, num[k] / denom, np.inf)
        return k, t

    def structural_edges(self) -> np.ndarray:
        """Return the 3D edges [M, 2, 3]: room corners, wall-floor/ceiling edges, boxes."""
        room = self.room
        v = room.vertices()
        v_next = np.roll(v, -1, axis=0)
        h = room.height
        segs = []
        for k in range(len(v)):
            segs.append([np.r_[v[k], 0.0], np.r_[v[k], h]])
            segs.append([np.r_[v[k], 0.0], np.r_[v_next[k], 0.0]])
            segs.append([np.r_[v[k], h], np.r_[v_next[k], h]])
        out = [np.array(segs)]
        out += [box.edges() for box in self.boxes]
        return np.concatenate(out, axis=0)

    def painted_edges(self) -> np.ndarray:
        """Return painted straight edges [M, 2, 3] on the walls (world).

        Outlines of doors, windows, posters and panels, and both edges of painted
        stripes, clipped to the wall; as painted, before later layers cover parts.
        """
        segs = []
        lengths = self.room.wall_lengths()
        for k, length in enumerate(lengths):
            surf = self.surfaces[2 + k]
            st = [rect.outline() for rect in surf.texture.rects()]     # [4, 2, 2] each
            for band in surf.texture.bands():
                for x in (band.lo, band.hi):
                    if not band.along_s and not 0.0 < x < self.room.height:
                        continue                 # on the wall-floor / ceiling edge
                    if band.along_s:
                        st.append(np.array([[[x, 0.0], [x, self.room.height]]]))
                    else:
                        st.append(np.array([[[0.0, x], [length, x]]]))
            if not st:
                continue
            st = np.concatenate(st, axis=0)
            s_vals = st[..., 0]
            inside = ~(np.all(s_vals <= 0, axis=1) | np.all(s_vals >= length, axis=1))
            st = st[inside]
            st[..., 0] = np.clip(st[..., 0], 0.0, length)
            segs.append(surf.origin + st[..., :1] * surf.axis_s + st[..., 1:] * surf.axis_t)
        if not segs:
            return np.zeros((0, 2, 3))
        return np.concatenate(segs, axis=0)


def _keep_nearer(t_best, sid, t_new, ids) -> None:
    closer = t_new < t_best
    t_best[closer] = t_new[closer]
    sid[closer] = ids[closer] if isinstance(ids, np.ndarray) else ids


def _cast_box(box: Box, origin: np.ndarray, dirs: np.ndarray) -> tuple:
    """Slab-test rays against one box; return (t_enter [N] or inf, face index [N] 0..4)."""
    R = box.R
    o = R.T @ (origin - np.array([box.center[0], box.center[1], box.z0]))
    d = dirs @ R                                                       # into box frame
    lo = (-box.half[0], -box.half[1], 0.0)
    hi = (box.half[0], box.half[1], box.height)
    n = len(d)
    t_near = np.full(n, -np.inf)
    t_far = np.full(n, np.inf)
    face = np.zeros(n, dtype=np.int64)
    with np.errstate(divide='ignore', invalid='ignore'):
        for a in range(3):
            da = d[:, a]
            inv = 1.0 / da
            ta, tb = (lo[a] - o[a]) * inv, (hi[a] - o[a]) * inv
            near = np.fmin(ta, tb)
            later = near > t_near
            t_near = np.where(later, near, t_near)
            # A ray moving along +axis enters through the face whose normal is -axis.
            face_a = 4 if a == 2 else 2 * a + (da > 0)
            face = np.where(later, face_a, face)
            t_far = np.fmin(t_far, np.fmax(ta, tb))
    hit = (t_near <= t_far) & (t_near > _EPS)
    return np.where(hit, t_near, np.inf), face


# --- Scene recipes ---------------------------------------------------------------------

# Outward wall-normal headings (deg): wall directions fall on two Manhattan frames 30 deg
# apart, {0, 90} and {30, 120}, so the room is Atlanta, not Manhattan.
_WALL_NORMALS_DEG = np.array([0.0, 30.0, 90.0, 120.0, 180.0, 270.0, 300.0])
_WALL_OFFSETS = np.array([3.0, 3.1, 2.8, 3.2, 3.1, 2.9, 3.2])
_ROOM_HEIGHT = 2.8
# New scenes go at the end: a scene's index seeds its textures and layout.
SCENE_NAMES = ('atlanta_room', 'office_boxes', 'lowtex_lines', 'loop_room')


def atlanta_directions() -> np.ndarray:
    """Return the dominant directions [5, 3] of every scene: vertical, then 4 horizontal."""
    headings = np.deg2rad(np.array([0.0, 30.0, 90.0, 120.0]))
    horiz = np.stack([np.cos(headings), np.sin(headings), np.zeros(4)], axis=1)
    return np.concatenate([[[0.0, 0.0, 1.0]], horiz])


def build_scene(name: str, seed: int = 0) -> Scene:
    """Build the named scene; `seed` varies textures and box placement, not the room.

    Raises:
        ValueError: on an unknown scene name.
    """
    if name not in SCENE_NAMES:
        raise ValueError(f'unknown synthetic scene {name!r}; choose one of {SCENE_NAMES}')
    rng = np.random.default_rng([seed, SCENE_NAMES.index(name), 17])
    room = Room(np.deg2rad(_WALL_NORMALS_DEG), _WALL_OFFSETS.copy(), _ROOM_HEIGHT)
    lengths = room.wall_lengths()
    recipe = {'atlanta_room': _atlanta_room, 'office_boxes': _office_boxes,
              'lowtex_lines': _lowtex_lines, 'loop_room': _loop_room}[name]
    walls, floor, ceiling, n_boxes, box_tex, stack = recipe(rng, lengths, room.height)
    boxes = _place_boxes(rng, room, n_boxes, box_tex, stack)
    return Scene(name, room, walls, floor, ceiling, boxes, atlanta_directions())


def _color(rng, lo=0.15, hi=0.95) -> tuple:
    return tuple(rng.uniform(lo, hi, 3))


def _seed(rng) -> int:
    return int(rng.integers(0, 2 ** 31 - 1))


def _poster(rng, s0, t0, w, h) -> Rect:
    kind = rng.integers(0, 4)
    if kind == 0:
        inner = [Checker(rng.uniform(0.06, 0.15), _color(rng), _color(rng))]
    elif kind == 1:
        inner = [Fill(_color(rng, 0.5, 0.95)),
                 Blobs(rng.uniform(0.05, 0.1), 0.55, _color(rng, 0.0, 0.5), _seed(rng)),
                 Blobs(rng.uniform(0.04, 0.08), 0.62, _color(rng), _seed(rng))]
    elif kind == 2:
        inner = [Fill(_color(rng, 0.6, 0.95))]
        for k in range(int(rng.integers(3, 7))):
            lo = rng.uniform(0.05, h - 0.1)
            inner.append(Band(lo, lo + rng.uniform(0.02, 0.08), _color(rng, 0.0, 0.6)))
        for k in range(int(rng.integers(1, 4))):
            lo = rng.uniform(0.05, w - 0.1)
            inner.append(Band(lo, lo + rng.uniform(0.02, 0.06), _color(rng, 0.0, 0.6),
                              along_s=True))
    else:
        inner = [Fill(_color(rng, 0.3, 0.9))]
        for k in range(int(rng.integers(4, 9))):
            a, b = rng.uniform(0, w - 0.1), rng.uniform(0, h - 0.1)
            inner.append(Rect(a, b, a + rng.uniform(0.06, 0.3), b + rng.uniform(0.06, 0.3),
                              [Fill(_color(rng))]))
    return Rect(s0, t0, s0 + w, t0 + h, inner, frame=0.025, frame_color=_color(rng, 0.0, 0.25))


def _door(rng, s0, color, flat=False) -> Rect:
    wood = [Fill(color)] + ([] if flat else [Noise(0.3, 0.08, _seed(rng), octaves=2)])
    wood.append(Rect(0.72, 0.95, 0.80, 1.0, [Fill((0.85, 0.8, 0.3))]))
    return Rect(s0, 0.0, s0 + 0.9, 2.05, wood, frame=0.06, frame_color=(0.12, 0.1, 0.08))


def _window(rng, s0, w, flat=False) -> Rect:
    inner = [Fill((0.62, 0.78, 0.92))]
    if not flat:
        inner.append(Noise(0.5, 0.12, _seed(rng), octaves=2))
    inner += [Band(0.5 * w - 0.02, 0.5 * w + 0.02, (0.95, 0.95, 0.95), along_s=True),
              Band(0.58, 0.62, (0.95, 0.95, 0.95))]
    return Rect(s0, 0.9, s0 + w, 2.1, inner, frame=0.06, frame_color=(0.92, 0.92, 0.9))


def _poster_column(rng, s0, w) -> list:
    """Return one poster, or two stacked, hung between 0.9 m and 2.5 m."""
    if rng.random() < 0.5:
        h_lo, h_hi = rng.uniform(0.3, 0.55, 2)
        return [_poster(rng, s0, 0.9, w, h_lo), _poster(rng, s0, 2.5 - h_hi, w, h_hi)]
    h = float(rng.uniform(0.4, 0.9))
    return [_poster(rng, s0, float(rng.uniform(0.9, 2.4 - h)), w, h)]


def _wall_items(rng, length: float, n_items: int, kinds: tuple, door_color, flat=False,
                gap=(0.25, 0.7)) -> list:
    """Lay out up to n_items non-overlapping doors / windows / posters left to right."""
    items, s = [], rng.uniform(0.2, 0.5)
    for _ in range(n_items):
        kind = kinds[int(rng.integers(0, len(kinds)))]
        width = {'door': 0.9, 'window': 1.1}.get(kind) or float(rng.uniform(0.4, 1.0))
        if s + width > length - 0.2:
            break
        if kind == 'door':
            items.append(_door(rng, s, door_color, flat))
        elif kind == 'window':
            items.append(_window(rng, s, width, flat))
        else:
            items.extend(_poster_column(rng, s, width))
        s += width + rng.uniform(*gap)
    return items


def _wainscot(rng, length) -> Rect:
    """Return a tiled lower-wall panel with a chair rail (strong horizontal line)."""
    size = float(rng.uniform(0.12, 0.2))
    tiles = [Fill(_color(rng, 0.4, 0.8)),
             Grid(size, size, 0.008, (0.9, 0.9, 0.88), stagger=False, jitter=0.12,
                  seed=_seed(rng))]
    return Rect(-0.1, 0.0, length + 0.1, 0.9, tiles, frame=0.04, frame_color=(0.3, 0.22, 0.15))


def _plaster(rng, amp=0.06) -> list:
    return [Fill(_color(rng, 0.55, 0.9)), Noise(0.4, amp, _seed(rng))]


def _bricks(rng) -> list:
    return [Fill(_color(rng, 0.45, 0.75) * np.array([1.0, 0.55, 0.45])),
            Grid(0.24, 0.08, 0.012, (0.8, 0.78, 0.72), jitter=0.18, seed=_seed(rng)),
            Noise(0.2, 0.05, _seed(rng), octaves=2)]


def _baseboard():
    return Band(0.0, 0.1, (0.2, 0.18, 0.16))


def _atlanta_room(rng, lengths, height):
    walls = []
    for k, length in enumerate(lengths):
        door = _color(rng, 0.3, 0.6)
        if k % 3 == 0:
            layers = _plaster(rng) + [_wainscot(rng, length)]
            layers += _wall_items(rng, length, 5, ('door', 'window', 'poster'), door)
        elif k % 3 == 1:
            layers = _bricks(rng) + _wall_items(rng, length, 3, ('window', 'poster'), door)
        else:
            layers = _plaster(rng) + _wall_items(rng, length, 6, ('door', 'poster', 'poster'),
                                                 door, gap=(0.15, 0.4))
        walls.append(Texture(layers + [_baseboard()]))
    floor = Texture([Checker(0.6, (0.55, 0.52, 0.48), (0.35, 0.33, 0.3)),
                     Noise(0.3, 0.06, _seed(rng))])
    ceiling = Texture([Fill((0.92, 0.92, 0.9)),
                       Grid(0.6, 0.6, 0.015, (0.7, 0.7, 0.7), stagger=False)])
    return walls, floor, ceiling, 6, lambda: _busy_box(rng), False


def _office_boxes(rng, lengths, height):
    walls = []
    for length in lengths:
        base = _plaster(rng, 0.1) + [Blobs(0.12, 0.7, _color(rng, 0.2, 0.6), _seed(rng))]
        items = _wall_items(rng, length, 6, ('door', 'window', 'poster', 'poster'),
                            _color(rng, 0.3, 0.6), gap=(0.15, 0.4))
        walls.append(Texture(base + items + [_baseboard()]))
    floor = Texture([Fill((0.4, 0.42, 0.45)), Noise(0.25, 0.1, _seed(rng)),
                     Blobs(0.08, 0.68, (0.25, 0.27, 0.3), _seed(rng)),
                     Grid(0.5, 0.5, 0.01, (0.2, 0.2, 0.22), stagger=False)])
    ceiling = Texture([Fill((0.9, 0.9, 0.88)),
                       Grid(0.6, 0.6, 0.02, (0.6, 0.6, 0.6), stagger=False)])
    return walls, floor, ceiling, 11, lambda: _busy_box(rng), True


def _lowtex_lines(rng, lengths, height):
    walls = []
    for length in lengths:
        layers = [Fill(_color(rng, 0.55, 0.85))]
        # Painted stripes first, so doors and windows cover them.
        for k in range(int(rng.integers(1, 3))):
            lo = float(rng.uniform(0.3, 2.4))
            layers.append(Band(lo, lo + rng.uniform(0.03, 0.08), _color(rng, 0.1, 0.5)))
        if rng.random() < 0.5:
            lo = float(rng.uniform(0.3, length - 0.3))
            layers.append(Band(lo, lo + 0.05, _color(rng, 0.1, 0.5), along_s=True))
        layers += _wall_items(rng, length, 2, ('door', 'window'), _color(rng, 0.25, 0.5),
                              flat=True)
        walls.append(Texture(layers + [_baseboard()]))
    floor = Texture([Fill((0.5, 0.47, 0.42))])
    ceiling = Texture([Fill((0.93, 0.93, 0.92))])

    def plain_box():
        c = _color(rng, 0.3, 0.8)
        return [Texture([Fill(c), Band(0.0, 0.03, (0.15, 0.15, 0.15))]) for _ in range(5)]

    return walls, floor, ceiling, 3, plain_box, False


def _loop_room(rng, lengths, height):
    """Return the atlanta_room look with more boxes, some stacked: more depth edges.

    The boxes in front of the walls are where a real sensor's registration shadows and
    flying pixels show, and what the looped walk sees again on every lap.
    """
    walls, floor, ceiling, _, box_tex, _ = _atlanta_room(rng, lengths, height)
    return walls, floor, ceiling, 9, box_tex, True


def _busy_box(rng) -> list:
    out = []
    for face in range(5):
        kind = rng.integers(0, 3)
        if kind == 0:
            layers = [Checker(rng.uniform(0.08, 0.16), _color(rng), _color(rng))]
        elif kind == 1:
            layers = [Fill(_color(rng, 0.4, 0.9)),
                      Blobs(0.06, 0.6, _color(rng, 0.0, 0.5), _seed(rng)),
                      Noise(0.2, 0.08, _seed(rng))]
        else:
            layers = [Fill((0.7, 0.55, 0.35)), Noise(0.15, 0.1, _seed(rng)),
                      Band(0.2, 0.26, (0.85, 0.8, 0.6)), Band(0.3, 0.33, (0.3, 0.2, 0.1),
                                                               along_s=True)]
        out.append(Texture(layers))
    return out


def _place_boxes(rng, room: Room, n: int, textures, stack: bool) -> list:
    """Scatter n boxes near the walls, aligned to a wall heading, clear of the camera zone."""
    lengths = room.wall_lengths()
    v = room.vertices()
    boxes, footprints = [], []
    for attempt in range(50 * n):
        if len(boxes) >= n:
            break
        k = int(rng.integers(0, len(lengths)))
        hx, hy = rng.uniform(0.2, 0.5), rng.uniform(0.2, 0.45)
        height = float(rng.uniform(0.35, 1.2))
        along = rng.uniform(0.2, 0.8)
        a_s = (v[(k + 1) % len(v)] - v[k]) / lengths[k]
        inward = -room.normals[k, :2]
        gap = rng.uniform(0.05, 0.6)
        center = v[k] + along * lengths[k] * a_s + (gap + hy) * inward
        # Local x runs along the wall; a quarter of the boxes sit at the other family's
        # heading (30 deg off), still an Atlanta direction.
        yaw = float(np.arctan2(a_s[1], a_s[0]))
        if rng.random() < 0.25:
            on_first_frame = abs(np.rad2deg(yaw) % 90.0 - 45.0) > 30.0   # heading 0 mod 90
            yaw += np.deg2rad(30.0 if on_first_frame else -30.0)
        radius = float(np.hypot(hx, hy))
        corners = Box(center, np.array([hx, hy]), height, yaw).corners()[:4, :2]
        # Camera keeps within ~0.6 m of the origin; boxes stay 1.5 m clear of it.
        if (np.linalg.norm(center) - radius < 1.5 or not room.contains(corners, 0.02).all()
                or any(np.linalg.norm(center - c) < radius + r + 0.05 for c, r in footprints)):
            continue
        boxes.append(Box(center, np.array([hx, hy]), height, yaw, 0.0, textures()))
        footprints.append((center, radius))
        if stack and len(boxes) < n and rng.random() < 0.4:
            s = rng.uniform(0.5, 0.9)
            boxes.append(Box(center.copy(), np.array([hx * s, hy * s]),
                             float(rng.uniform(0.2, 0.5)), yaw, height, textures()))
    return boxes
