"""Procedural animal toy figurines: six species, a parent and a child of each.

Each animal is a smooth union of signed-distance primitives (ellipsoids and round
cones) sampled on a regular grid and meshed with marching cubes, so the surface is
closed, single-piece and consistently wound. Colour is per vertex: every vertex takes
the part of its nearest primitive (leg, mane, eye, horn ...) and that part's pattern
(stripes, Voronoi patches) as a function of position. All randomness is seeded per
animal, so a build is bit-identical across calls and processes.

Figures are laid out in design units (about a centimetre on a parent, ground at z = 0),
children with a bigger head, shorter legs and neck; the mesh is then scaled to the
target height. Model frame: metres, +z up (feet at the bottom, soles flat), +x the
direction the animal faces, centred on its axis-aligned bounding-box centre.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from synthgen.assets.mesh import AssetMesh

__all__ = ["ANIMAL_NAMES", "BUILDER_VERSION", "DISPLAY_NAMES", "build_animal"]

BUILDER_VERSION = 1

ANIMAL_NAMES: tuple[str, ...] = (
    "giraffe_parent", "giraffe_child", "zebra_parent", "zebra_child",
    "lion_parent", "lion_child", "elephant_parent", "elephant_child",
    "tiger_parent", "tiger_child", "rhino_parent", "rhino_child",
)  # fmt: skip

DISPLAY_NAMES: dict[str, str] = {
    name: f"{name.split('_')[1].capitalize()} {name.split('_')[0]}" for name in ANIMAL_NAMES
}

# Total height along z, metres: parents toy-figurine sized, children about 6 cm.
_HEIGHT_M = {
    "giraffe_parent": 0.118, "giraffe_child": 0.068, "zebra_parent": 0.100, "zebra_child": 0.062,
    "lion_parent": 0.095, "lion_child": 0.058, "elephant_parent": 0.085, "elephant_child": 0.056,
    "tiger_parent": 0.088, "tiger_child": 0.055, "rhino_parent": 0.076, "rhino_child": 0.050,
}  # fmt: skip
_VOXEL_M = 0.0016  # marching-cubes grid spacing for a 0.10 m parent, metres
_MAX_FACES = 20_000  # decimate above this many faces

_Rgb = tuple[int, int, int]
_EYE: _Rgb = (22, 18, 16)


# --------------------------------------------------------------------------- primitives


def _frame(axis: np.ndarray) -> np.ndarray:
    """(3, 3) rotation whose columns are e1 = axis, e2 horizontal (left), e3 = e1 x e2."""
    e1 = np.asarray(axis, dtype=np.float64)
    e1 = e1 / np.linalg.norm(e1)
    e2 = np.cross([0.0, 0.0, 1.0], e1)
    if np.linalg.norm(e2) < 1e-9:
        e2 = np.array([0.0, 1.0, 0.0])
    e2 = e2 / np.linalg.norm(e2)
    return np.stack([e1, e2, np.cross(e1, e2)], axis=1)


def _smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum; k is the blend width (design units)."""
    if k <= 0.0:
        return np.minimum(a, b)
    h = np.maximum(k - np.abs(a - b), 0.0) / k
    return np.minimum(a, b) - h * h * k * 0.25


@dataclass(frozen=True, eq=False)
class _Ellipsoid:
    """Ellipsoid with semi-axes `radii` along the columns of `_frame(axis)`."""

    part: str
    centre: tuple[float, float, float]
    radii: tuple[float, float, float]
    axis: tuple[float, float, float] = (1.0, 0.0, 0.0)
    blend: float = 0.0

    def sdf(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Approximate signed distance (Quilez's bound), broadcasting x, y, z."""
        rot = _frame(np.array(self.axis))
        c = self.centre
        px, py, pz = x - c[0], y - c[1], z - c[2]
        k0 = 0.0
        k1 = 0.0
        for i in range(3):
            q = rot[0, i] * px + rot[1, i] * py + rot[2, i] * pz
            k0 = k0 + (q / self.radii[i]) ** 2
            k1 = k1 + (q / self.radii[i] ** 2) ** 2
        k0 = np.sqrt(k0)
        return k0 * (k0 - 1.0) / np.maximum(np.sqrt(k1), 1e-9)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned (lo, hi) corners, design units."""
        rot = _frame(np.array(self.axis))
        half = np.sqrt(((rot * np.asarray(self.radii)[None, :]) ** 2).sum(axis=1))
        c = np.asarray(self.centre)
        return c - half, c + half


@dataclass(frozen=True, eq=False)
class _RoundCone:
    """Capsule from `a` (radius ra) to `b` (radius rb) with a conical middle."""

    part: str
    a: tuple[float, float, float]
    b: tuple[float, float, float]
    ra: float
    rb: float
    blend: float = 0.0

    def __post_init__(self) -> None:
        length = float(np.linalg.norm(np.subtract(self.b, self.a)))
        if length <= abs(self.ra - self.rb):
            raise ValueError(f"round cone {self.part!r}: length {length:.3f} <= |ra - rb| {abs(self.ra - self.rb):.3f}")

    def sdf(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Exact signed distance (Quilez's sdRoundCone), broadcasting x, y, z."""
        a = np.asarray(self.a)
        ba = np.asarray(self.b) - a
        l2 = float(ba @ ba)
        rr = self.ra - self.rb
        a2 = l2 - rr * rr
        il2 = 1.0 / l2
        pax, pay, paz = x - a[0], y - a[1], z - a[2]
        t = pax * ba[0] + pay * ba[1] + paz * ba[2]
        u = t - l2
        x2 = (pax * l2 - ba[0] * t) ** 2 + (pay * l2 - ba[1] * t) ** 2 + (paz * l2 - ba[2] * t) ** 2
        y2 = t * t * l2
        z2 = u * u * l2
        k = np.sign(rr) * rr * rr * x2
        d_b = np.sqrt(x2 + z2) * il2 - self.rb
        d_a = np.sqrt(x2 + y2) * il2 - self.ra
        d_mid = (np.sqrt(x2 * a2 * il2) + t * rr) * il2 - self.ra
        return np.where(np.sign(u) * a2 * z2 > k, d_b, np.where(np.sign(t) * a2 * y2 < k, d_a, d_mid))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned (lo, hi) corners, design units."""
        a, b = np.asarray(self.a), np.asarray(self.b)
        return np.minimum(a - self.ra, b - self.rb), np.maximum(a + self.ra, b + self.rb)


_Prim = _Ellipsoid | _RoundCone


def _bezier(ctrl: list[tuple[float, float, float]], n: int) -> np.ndarray:
    """(n, 3) points on the Bezier curve with control points `ctrl`."""
    pts = np.asarray(ctrl, dtype=np.float64)
    out = []
    for t in np.linspace(0.0, 1.0, n):
        p = pts.copy()
        while len(p) > 1:
            p = (1.0 - t) * p[:-1] + t * p[1:]
        out.append(p[0])
    return np.array(out)


def _tube(part: str, points: np.ndarray, r0: float, r1: float, blend: float, first_blend: float) -> list[_Prim]:
    """Round cones along a polyline, radius tapering linearly from r0 to r1."""
    radii = np.linspace(r0, r1, len(points))
    prims: list[_Prim] = []
    for i in range(len(points) - 1):
        prims.append(
            _RoundCone(
                part,
                tuple(points[i]),
                tuple(points[i + 1]),
                float(radii[i]),
                float(radii[i + 1]),
                first_blend if i == 0 else blend,
            )
        )
    return prims


@dataclass(frozen=True)
class _Head:
    """A head frame: `p(f, l, u)` is the point f forward, l left, u up, times `scale`."""

    centre: tuple[float, float, float]
    axis: tuple[float, float, float]
    scale: float

    def p(self, f: float, l: float, u: float) -> tuple[float, float, float]:
        rot = _frame(np.array(self.axis))
        return tuple(np.asarray(self.centre) + self.scale * (rot @ np.array([f, l, u])))

    def d(self, f: float, l: float, u: float) -> tuple[float, float, float]:
        return tuple(_frame(np.array(self.axis)) @ np.array([f, l, u]))

    def local(self, v: np.ndarray) -> np.ndarray:
        """(n, 3) world points -> head coordinates (forward, left, up) / scale."""
        return (v - np.asarray(self.centre)) @ _frame(np.array(self.axis)) / self.scale


def _deg(angle: float) -> tuple[float, float, float]:
    """Unit vector in the xz plane, `angle` degrees above +x."""
    r = np.radians(angle)
    return (float(np.cos(r)), 0.0, float(np.sin(r)))


def _legs(
    tops: list[tuple[float, float, float]],
    knee_z: float,
    ankle_z: float,
    radii: tuple[float, float, float],
    foot: str,
    foot_r: float,
    knee_dx: tuple[float, float] = (0.0, 0.0),
    hind_scale: float = 1.0,
    blend: float = 0.5,
) -> list[_Prim]:
    """Four legs: tops ordered front-left, front-right, back-left, back-right.

    `radii` are (top, knee, ankle). `foot` is "hoof" (short dark cylinder), "paw"
    (forward ellipsoid) or "pad" (elephant column foot); soles sit on z = 0.
    """
    prims: list[_Prim] = []
    for i, top in enumerate(tops):
        hind = i >= 2
        x, y, _ = top
        r_top = radii[0] * (hind_scale if hind else 1.0)
        knee = (x + knee_dx[1 if hind else 0], y, knee_z)
        ankle = (x, y, ankle_z)
        prims.append(_RoundCone("leg", top, knee, r_top, radii[1], blend))
        prims.append(_RoundCone("leg", knee, ankle, radii[1], radii[2], 0.1))
        if foot == "hoof":
            prims.append(_RoundCone("hoof", ankle, (x, y, 0.45 * foot_r), radii[2], foot_r, 0.12))
        elif foot == "paw":
            prims.append(
                _Ellipsoid(
                    "paw",
                    (x + 0.35 * foot_r, y, 0.55 * foot_r),
                    (1.35 * foot_r, foot_r, 0.85 * foot_r),
                    blend=0.25,
                )
            )
        else:
            prims.append(_RoundCone("foot", ankle, (x, y, 0.5 * foot_r), radii[2], foot_r, 0.15))
    return prims


def _four(x_front: float, x_back: float, y: float, z_front: float, z_back: float) -> list[tuple[float, float, float]]:
    return [(x_front, y, z_front), (x_front, -y, z_front), (x_back, y, z_back), (x_back, -y, z_back)]


def _lerp(a: tuple, b: tuple, t: float, off: tuple | np.ndarray = (0.0, 0.0, 0.0)) -> tuple[float, float, float]:
    """The point a + t (b - a) + off."""
    return tuple(np.asarray(a) * (1 - t) + np.asarray(b) * t + np.asarray(off))


def _eyes(prims: list[_Prim], head: _Head, f: float, l: float, u: float, r: float) -> list[_Prim]:
    """Two eye beads where the rays from the head centre towards (f, +-l, u) leave `prims`."""
    eyes: list[_Prim] = []
    for s in (1, -1):
        origin = np.asarray(head.centre)
        ray = np.asarray(head.p(f, s * l, u)) - origin
        pts = origin + np.linspace(0.0, 3.0, 601)[:, None] * ray
        d = np.min([p.sdf(pts[:, 0], pts[:, 1], pts[:, 2]) for p in prims], axis=0)
        exit_pt = pts[np.argmax(d > 0)]
        centre = exit_pt - 0.3 * r * head.scale * ray / np.linalg.norm(ray)
        eyes.append(_Ellipsoid("eye", tuple(centre), (r * head.scale,) * 3, blend=0.03))
    return eyes


@dataclass
class _Figure:
    """An animal before meshing: primitives plus the frames its colouring needs."""

    prims: list[_Prim]
    colour: Callable[[_Figure, np.ndarray, np.ndarray, np.random.Generator], np.ndarray]
    info: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- pattern helpers


def _noise(v: np.ndarray, rng: np.random.Generator, wavelength: float, octaves: int = 3) -> np.ndarray:
    """Smooth deterministic noise in about [-1, 1]: a sum of random plane waves."""
    out = np.zeros(len(v))
    amp, total = 1.0, 0.0
    for o in range(octaves):
        for _ in range(3):
            k = rng.normal(size=3)
            k *= 2.0 * np.pi / (wavelength / 2.0**o) / np.linalg.norm(k)
            out += amp * np.sin(v @ k + rng.uniform(0.0, 2.0 * np.pi))
            total += amp
        amp *= 0.5
    return out / total * 1.7


def _paint(rgb: np.ndarray, mask: np.ndarray, colour: _Rgb) -> None:
    rgb[mask] = colour


def _mix(a: _Rgb, b: _Rgb, t: np.ndarray) -> np.ndarray:
    """(n, 3) float colours from a (t = 0) to b (t = 1)."""
    t = np.clip(t, 0.0, 1.0)[:, None]
    return np.asarray(a, dtype=np.float64) * (1.0 - t) + np.asarray(b, dtype=np.float64) * t


def _ramp(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """0 below lo, 1 above hi, linear between (soft pattern edges survive vertex interpolation)."""
    return np.clip((x - lo) / (hi - lo), 0.0, 1.0)


def _along(v: np.ndarray, a: tuple[float, float, float], b: tuple[float, float, float]) -> np.ndarray:
    """Coordinate of each vertex along the segment a -> b, in design units from a."""
    d = np.subtract(b, a)
    return (v - np.asarray(a)) @ (d / np.linalg.norm(d))


def _arc_position(v: np.ndarray, polyline: np.ndarray) -> tuple[np.ndarray, float]:
    """Arc length (design units) of each vertex's nearest polyline point, and the total length."""
    from scipy.spatial import cKDTree

    steps = np.linspace(0.0, 1.0, 20, endpoint=False)
    seg = np.diff(polyline, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    start = np.concatenate([[0.0], np.cumsum(seg_len)])
    dense = (polyline[:-1, None, :] + steps[None, :, None] * seg[:, None, :]).reshape(-1, 3)
    arc = (start[:-1, None] + steps[None, :] * seg_len[:, None]).reshape(-1)
    return arc[cKDTree(dense).query(v)[1]], float(start[-1])


# --------------------------------------------------------------------------- giraffe


def _giraffe(child: bool) -> _Figure:
    """Giraffe: long legs and neck, ossicones, a short mane ridge."""
    hs, ls, ns = (1.28, 0.72, 0.72) if child else (1.0, 1.0, 1.0)
    bz = 4.7 * ls + 1.3  # body centre height
    prims: list[_Prim] = [
        _Ellipsoid("body", (0.0, 0.0, bz), (2.35, 1.05, 1.25), axis=_deg(14)),
        _Ellipsoid("body", (1.25, 0.0, bz + 0.35), (1.2, 1.05, 1.2), blend=0.6),
        _Ellipsoid("body", (-1.35, 0.0, bz - 0.2), (1.05, 0.98, 1.05), blend=0.6),
    ]
    prims += _legs(
        _four(1.55, -1.6, 0.55, bz + 0.1, bz - 0.35),
        knee_z=2.55 * ls,
        ankle_z=0.55 * ls,
        radii=(0.55, 0.3, 0.24),
        foot="hoof",
        foot_r=0.3,
        knee_dx=(0.05, -0.2),
        hind_scale=1.15,
        blend=0.45,
    )
    neck_a = (1.75, 0.0, bz + 0.7)
    neck_b = (neck_a[0] + 2.05 * ns, 0.0, neck_a[2] + 4.4 * ns)
    prims.append(_RoundCone("neck", neck_a, neck_b, 0.85, 0.42, 0.5))
    head = _Head((neck_b[0] + 0.55 * hs, 0.0, neck_b[2] + 0.05 * hs), _deg(-28), hs)
    prims += [
        _Ellipsoid("head", head.p(0, 0, 0), (0.85 * hs, 0.48 * hs, 0.5 * hs), axis=head.axis, blend=0.4),
        _Ellipsoid("muzzle", head.p(0.75, 0, -0.08), (0.45 * hs, 0.36 * hs, 0.38 * hs), axis=head.axis, blend=0.35),
        _Ellipsoid(
            "mane",
            _lerp(neck_a, neck_b, 0.55, off=(-0.5, 0, 0.25)),
            (2.3 * ns, 0.14, 0.35),
            axis=tuple(np.subtract(neck_b, neck_a)),
            blend=0.2,
        ),
    ]
    for s in (1, -1):
        base = head.p(-0.45, 0.2 * s, 0.35)
        tip = head.p(-0.62, 0.27 * s, 1.05)
        prims.append(_RoundCone("ossicone", base, tip, 0.16 * hs, 0.13 * hs, 0.1))
        prims.append(_Ellipsoid("knob", tip, (0.18 * hs,) * 3, blend=0.05))
        prims.append(
            _Ellipsoid(
                "ear",
                head.p(-0.62, 0.62 * s, 0.3),
                (0.42 * hs, 0.22 * hs, 0.14 * hs),
                axis=head.d(-0.5, s, 0.25),
                blend=0.12,
            )
        )
    prims += _eyes(prims, head, 0.05, 0.4, 0.2, 0.13)
    tail = _bezier([(-2.2, 0, bz + 0.05), (-2.7, 0, bz - 0.4), (-2.75, 0, bz - 1.6 * ls - 0.6)], 5)
    prims += _tube("tail", tail, 0.17, 0.12, 0.05, 0.25)
    prims.append(_Ellipsoid("tuft", tuple(tail[-1] + [0, 0, -0.3]), (0.17, 0.17, 0.38), blend=0.1))
    return _Figure(prims, _colour_giraffe, {"head": head, "bz": bz, "ls": ls})


def _colour_giraffe(fig: _Figure, v: np.ndarray, part: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Tan coat with irregular brown Voronoi patches; plain face and lower legs."""
    from scipy.spatial import cKDTree

    tan, cream, brown = (226, 180, 98), (240, 222, 170), (128, 72, 32)
    rgb = _mix(tan, cream, 0.15 + 0.25 * _noise(v, rng, 3.0))
    # Voronoi patches: sites are random vertices, the network between cells stays tan.
    n_sites = max(12, int(len(v) / 45))
    sites = v[rng.choice(len(v), n_sites, replace=False)]
    d, idx = cKDTree(sites).query(v, k=2)
    gap = d[:, 1] - d[:, 0]
    warp = 0.06 * _noise(v, rng, 1.2)
    ls = fig.info["ls"]
    patchy = np.isin(part, ["body", "neck", "leg", "head", "tail"]) & (v[:, 2] > 1.3 * ls)
    head_local = fig.info["head"].local(v)
    patchy &= ~((part == "head") & (head_local[:, 0] > 0.1))  # face stays plain
    t = _ramp(gap - warp, 0.12, 0.24) * patchy
    shade = rng.uniform(0.85, 1.1, n_sites)[idx[:, 0]]
    rgb = rgb * (1.0 - t[:, None]) + np.asarray(brown)[None, :] * (shade * t)[:, None]
    _paint(rgb, np.isin(part, ["hoof", "knob", "tuft"]), (60, 40, 28))
    _paint(rgb, part == "mane", (118, 70, 36))
    _paint(rgb, part == "muzzle", (225, 200, 160))
    _paint(rgb, part == "ossicone", (200, 160, 95))
    _paint(rgb, part == "ear", (215, 175, 110))
    _paint(rgb, part == "eye", _EYE)
    return rgb


# --------------------------------------------------------------------------- zebra


def _zebra(child: bool) -> _Figure:
    """Zebra: horse build with an upright mane ridge and tufted tail."""
    hs, ls, ns = (1.3, 0.8, 0.8) if child else (1.0, 1.0, 1.0)
    bz = 3.3 * ls + 1.6
    prims: list[_Prim] = [
        _Ellipsoid("body", (0.0, 0.0, bz), (2.9, 1.3, 1.5)),
        _Ellipsoid("body", (1.55, 0.0, bz + 0.05), (1.45, 1.25, 1.5), blend=0.6),
        _Ellipsoid("body", (-1.6, 0.0, bz + 0.1), (1.4, 1.35, 1.45), blend=0.6),
    ]
    prims += _legs(
        _four(1.9, -1.95, 0.72, bz - 0.3, bz - 0.2),
        knee_z=2.0 * ls,
        ankle_z=0.6 * ls,
        radii=(0.62, 0.34, 0.29),
        foot="hoof",
        foot_r=0.36,
        knee_dx=(0.05, -0.3),
        hind_scale=1.3,
        blend=0.6,
    )
    neck_a = (2.3, 0.0, bz + 0.45)
    neck_b = (neck_a[0] + 1.35 * ns, 0.0, neck_a[2] + 2.2 * ns)
    prims.append(_RoundCone("neck", neck_a, neck_b, 1.0, 0.62, 0.6))
    head = _Head((neck_b[0] + 0.85 * hs, 0.0, neck_b[2] - 0.35 * hs), _deg(-55), hs)
    prims += [
        _Ellipsoid("head", head.p(-0.25, 0, 0.05), (0.85 * hs, 0.6 * hs, 0.62 * hs), axis=head.axis, blend=0.4),
        _RoundCone("head", head.p(0.1, 0, 0), head.p(1.05, 0, 0), 0.5 * hs, 0.4 * hs, 0.3),
        _Ellipsoid(
            "mane",
            _lerp(neck_a, neck_b, 0.62, off=0.72 * _frame(np.subtract(neck_b, neck_a))[:, 2]),
            (1.45 * ns + 0.45, 0.2, 0.55),
            axis=tuple(np.subtract(neck_b, neck_a)),
            blend=0.2,
        ),
    ]
    for s in (1, -1):
        prims.append(
            _RoundCone("ear", head.p(-0.75, 0.33 * s, 0.45), head.p(-1.35, 0.5 * s, 0.85), 0.2 * hs, 0.07 * hs, 0.15)
        )
    prims += _eyes(prims, head, -0.35, 0.55, 0.3, 0.12)
    tail = _bezier([(-2.85, 0, bz + 0.5), (-3.35, 0, bz + 0.1), (-3.4, 0, bz - 1.7 * ls)], 5)
    prims += _tube("tail", tail, 0.17, 0.1, 0.05, 0.3)
    prims.append(_Ellipsoid("tuft", tuple(tail[-1] + [0, 0, -0.3]), (0.2, 0.2, 0.45), blend=0.1))
    return _Figure(prims, _colour_zebra, {"head": head, "bz": bz, "neck": (neck_a, neck_b)})


def _colour_zebra(fig: _Figure, v: np.ndarray, part: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """White with black stripes: vertical on the body, rings on legs, neck and tail."""
    white, black = (238, 236, 228), (24, 22, 22)
    head, bz = fig.info["head"], fig.info["bz"]
    neck_a, neck_b = fig.info["neck"]
    warp = 0.12 * _noise(v, rng, 2.5)
    s = np.zeros(len(v))
    period = np.full(len(v), 0.62)
    body = part == "body"
    # Body stripes vertical; on the haunch they turn near-horizontal, meeting the body
    # stripes along a slanted line as on a plains zebra.
    s[body] = v[body, 0] + 0.2 * (v[body, 2] - bz)
    haunch = body & (v[:, 0] - 0.45 * (v[:, 2] - bz) < -1.55)
    s[haunch] = (v[:, 2] + 0.3 * (v[:, 0] + 1.55))[haunch]
    period[haunch] = 0.58
    legs = np.isin(part, ["leg", "tail"])
    s[legs] = v[legs, 2]
    period[legs] = 0.45
    nk = np.isin(part, ["neck", "mane"])
    s[nk] = _along(v[nk], neck_a, neck_b)
    period[nk] = 0.55
    hl = head.local(v)
    hd = np.isin(part, ["head", "ear"])
    s[hd] = hl[hd, 0] * head.scale
    period[hd] = 0.32
    dark = _ramp(np.sin(2.0 * np.pi * (s + warp) / period), -0.25, 0.35)
    belly = body & (v[:, 2] < bz - 1.05) & (np.abs(v[:, 0]) < 1.6)
    dark[belly] = 0.0
    rgb = _mix(white, black, dark)
    _paint(rgb, np.isin(part, ["hoof", "tuft", "eye"]), black)
    _paint(rgb, (part == "head") & (hl[:, 0] > 0.75), (40, 34, 34))  # dark muzzle
    _paint(rgb, (part == "ear") & (hl[:, 0] < -1.15), black)
    return rgb


# --------------------------------------------------------------------------- lion / tiger


def _big_cat(child: bool, tiger: bool) -> _Figure:
    """Lion or tiger: long cat body, paws, long tail; lion mane (small on the cub), tiger cheek ruffs."""
    hs, ls = (1.3, 0.78) if child else (1.0, 1.0)
    blen = 3.2 if tiger else 2.8
    bz = 2.6 * ls + 1.25
    prims: list[_Prim] = [
        _Ellipsoid("body", (0.0, 0.0, bz), (blen, 1.2, 1.25)),
        _Ellipsoid("body", (blen - 1.5, 0.0, bz + 0.1), (1.3, 1.2, 1.3), blend=0.6),
        _Ellipsoid("body", (-blen + 1.3, 0.0, bz + 0.05), (1.2, 1.15, 1.2), blend=0.6),
    ]
    fx, bx = blen - 1.1, -blen + 1.05
    prims += _legs(
        _four(fx, bx, 0.68, bz - 0.1, bz - 0.1),
        knee_z=1.45 * ls,
        ankle_z=0.45,
        radii=(0.68, 0.42, 0.36),
        foot="paw",
        foot_r=0.42,
        knee_dx=(0.1, -0.45),
        hind_scale=1.3,
        blend=0.6,
    )
    neck_a = (blen - 0.8, 0.0, bz + 0.4)
    neck_b = (blen + 0.1, 0.0, bz + 1.3)
    prims.append(_RoundCone("neck", neck_a, neck_b, 1.0, 0.85, 0.5))
    head = _Head((neck_b[0] + 0.55 * hs, 0.0, neck_b[2] + 0.3 * hs), _deg(-8), hs)
    prims += [
        _Ellipsoid("head", head.p(0, 0, 0), (0.95 * hs, 0.9 * hs, 0.85 * hs), blend=0.4),
        _Ellipsoid("muzzle", head.p(0.72, 0, -0.3), (0.5 * hs, 0.56 * hs, 0.42 * hs), axis=head.axis, blend=0.3),
        _Ellipsoid("nose", head.p(1.12, 0, -0.1), (0.14 * hs, 0.2 * hs, 0.12 * hs), blend=0.12),
    ]
    for s in (1, -1):
        prims.append(
            _Ellipsoid(
                "ear",
                head.p(-0.3, 0.55 * s, 0.78),
                (0.16 * hs, 0.3 * hs, 0.3 * hs),
                axis=head.d(1.0, -0.4 * s, 0.0),
                blend=0.15,
            )
        )
        if tiger:
            prims.append(
                _Ellipsoid("cheek", head.p(0.05, 0.72 * s, -0.3), (0.42 * hs, 0.28 * hs, 0.36 * hs), blend=0.3)
            )
    prims += _eyes(prims, head, 0.7, 0.38, 0.22, 0.12)
    if not tiger and not child:
        # Mane: a ruff behind the face with a bumpy rim, and a fall down the chest.
        prims.append(_Ellipsoid("mane", head.p(-0.55, 0, -0.05), (0.85, 1.45, 1.55), blend=0.4))
        prims.append(_Ellipsoid("mane", (neck_a[0] + 0.5, 0.0, neck_a[2] + 0.1), (1.2, 1.25, 1.45), blend=0.5))
        for i, ang in enumerate(np.linspace(0, 2 * np.pi, 14, endpoint=False)):
            rr = 1.38 + 0.12 * (i % 2)
            prims.append(
                _Ellipsoid(
                    "mane",
                    head.p(-0.45 + 0.1 * (i % 3), rr * np.cos(ang), rr * 1.05 * np.sin(ang)),
                    (0.4, 0.38, 0.38),
                    blend=0.3,
                )
            )
    elif not tiger:
        prims.append(_Ellipsoid("mane", head.p(-0.5, 0, 0.1), (0.55, 0.9, 0.9), blend=0.3))
    tail_len = 1.25 if tiger else 1.0
    t0 = (-blen + 0.2, 0.0, bz + 0.35)
    tail = _bezier(
        [
            t0,
            (t0[0] - 1.3 * tail_len, 0, t0[2] - 0.2),
            (t0[0] - 2.0 * tail_len, 0, 0.5 * ls + 0.3),
            (t0[0] - 2.9 * tail_len, 0, 0.9 * ls + 0.4),
        ],
        9,
    )
    prims += _tube("tail", tail, 0.22, 0.16, 0.06, 0.3)
    if not tiger:
        prims.append(_Ellipsoid("tuft", tuple(tail[-1] + [-0.2, 0, 0.08]), (0.4, 0.28, 0.3), blend=0.12))
    info = {"head": head, "bz": bz, "tail": tail, "child": child}
    return _Figure(prims, _colour_tiger if tiger else _colour_lion, info)


def _colour_lion(fig: _Figure, v: np.ndarray, part: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Tawny with a pale belly and muzzle, dark brown mane and tail tuft; cubs faintly spotted."""
    tawny, pale, mane_c = (204, 150, 78), (232, 200, 148), (110, 60, 26)
    bz = fig.info["bz"]
    if fig.info["child"]:
        tawny, mane_c = (214, 168, 100), (176, 120, 60)
    under = (part == "body") * _ramp(bz - 0.5 - v[:, 2], 0.0, 0.6)
    rgb = _mix(tawny, pale, 0.15 + 0.2 * _noise(v, rng, 2.0) + 0.6 * under)
    mane = part == "mane"
    streak = 0.5 + 0.5 * _noise(v, rng, 0.8)
    rgb[mane] = _mix(mane_c, (70, 38, 18), streak)[mane]
    _paint(rgb, part == "tuft", (72, 40, 20))
    _paint(rgb, part == "muzzle", pale)
    _paint(rgb, part == "nose", (96, 52, 44))
    _paint(rgb, part == "ear", (150, 100, 50))
    _paint(rgb, part == "eye", _EYE)
    if fig.info["child"]:
        spots = np.isin(part, ["leg", "body"]) & (_noise(v, rng, 0.6, octaves=1) > 0.9)
        rgb[spots] *= 0.82
    return rgb


def _colour_tiger(fig: _Figure, v: np.ndarray, part: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Orange with black stripes thinning towards a white belly; ringed tail, white muzzle."""
    orange, white, black = (230, 122, 30), (244, 238, 224), (22, 18, 16)
    bz, head, tail = fig.info["bz"], fig.info["head"], fig.info["tail"]
    rgb = _mix(orange, (240, 150, 50), 0.5 + 0.3 * _noise(v, rng, 2.0))
    warp = 0.15 * _noise(v, rng, 1.8)
    ht = (v[:, 2] - (bz - 1.25)) / 2.5  # 0 at the belly, 1 on the back
    thick = np.clip(ht, 0, 1) + 0.35 * _noise(v, rng, 0.9)
    body = np.isin(part, ["body", "neck"])
    stripe = body & (np.sin(2.0 * np.pi * (v[:, 0] + 0.2 * np.abs(v[:, 1]) + warp) / 0.6) > 0.8 - 1.1 * thick)
    stripe &= ht > 0.25 + 0.1 * _noise(v, rng, 0.7)
    legs = part == "leg"
    stripe |= legs & (v[:, 2] > 0.9) & (np.sin(2.0 * np.pi * (v[:, 2] + warp) / 0.5) > 0.3)
    # Tail rings by arc length along the tail's centre line, black tip.
    ta, tail_len = _arc_position(v, tail)
    tl = part == "tail"
    stripe |= tl & ((np.sin(2.0 * np.pi * ta / 0.5) > 0.1) | (ta > tail_len - 0.35))
    hl = head.local(v)
    hd = part == "head"
    stripe |= hd & (hl[:, 2] > 0.2) & (np.sin(2.0 * np.pi * (hl[:, 1] * 2.2 + warp) / 0.5) > 0.55)
    stripe |= hd & (hl[:, 2] < 0.3) & (np.abs(hl[:, 1]) > 0.55) & (np.sin(2.0 * np.pi * (hl[:, 2] + warp) / 0.35) > 0.4)
    rgb[stripe] = black
    belly = (body & (ht < 0.33 + 0.6 * warp)) | (legs & (np.abs(v[:, 1]) < 0.55) & (v[:, 2] > 0.6))
    rgb[belly & ~stripe] = white
    _paint(rgb, np.isin(part, ["muzzle", "cheek"]), white)
    _paint(rgb, (part == "paw") & (v[:, 2] < 0.25), (236, 220, 196))
    _paint(rgb, part == "nose", (190, 110, 100))
    _paint(rgb, part == "ear", (40, 30, 24))
    _paint(rgb, part == "eye", _EYE)
    return rgb


# --------------------------------------------------------------------------- elephant


def _elephant(child: bool) -> _Figure:
    """Elephant: column legs, big flat ears, a curled trunk, tusks on the parent."""
    hs, ls = (1.28, 0.82) if child else (1.0, 1.0)
    bz = 2.7 * ls + 2.0
    prims: list[_Prim] = [
        _Ellipsoid("body", (0.0, 0.0, bz), (2.8, 1.85, 2.0), axis=_deg(4)),
        _Ellipsoid("body", (1.0, 0.0, bz + 0.35), (1.7, 1.75, 1.8), blend=0.7),
    ]
    tops = _four(1.65, -1.7, 1.0, bz - 0.4, bz - 0.4)
    prims += _legs(
        tops,
        knee_z=1.6 * ls,
        ankle_z=0.5,
        radii=(1.0, 0.82, 0.8),
        foot="pad",
        foot_r=0.86,
        knee_dx=(0.05, -0.1),
        hind_scale=1.1,
        blend=0.7,
    )
    head = _Head((3.0 + 0.15 * hs, 0.0, bz + 0.85), _deg(-20), hs)
    prims += [
        _Ellipsoid("head", head.p(0, 0, 0), (1.2 * hs, 1.15 * hs, 1.3 * hs), axis=head.axis, blend=0.7),
        _Ellipsoid("head", head.p(-0.1, 0, 0.75), (0.85 * hs, 0.9 * hs, 0.6 * hs), blend=0.4),
    ]
    root = head.p(0.95, 0, -0.35)
    bottom = 0.55 * ls + 0.35
    trunk = _bezier(
        [
            root,
            (root[0] + 0.75 * hs, 0, root[2] - 0.6),
            (root[0] + 0.9 * hs, 0, bottom + 0.6),
            (root[0] + 0.85 * hs, 0, bottom),
            (root[0] + 1.35 * hs, 0, bottom + 0.1),
        ],
        11,
    )
    prims += _tube("trunk", trunk, 0.55 * hs, 0.24 * hs, 0.1, 0.5)
    ears = {}
    for s in (1, -1):
        ears[s] = _Ellipsoid(
            "ear",
            head.p(-0.5, 1.35 * s, -0.75),
            (1.45 * hs, 0.2 * hs, 1.65 * hs),
            axis=(-0.6, s, 0.0),
            blend=0.35,
        )
        prims.append(ears[s])
        if not child:
            tusk = _bezier([head.p(0.7, 0.5 * s, -0.85), head.p(1.4, 0.62 * s, -1.45), head.p(2.2, 0.55 * s, -1.1)], 5)
            prims += _tube("tusk", tusk, 0.17, 0.07, 0.04, 0.15)
    prims += _eyes(prims, head, 0.72, 0.72, 0.25, 0.11)
    tail = _bezier([(-2.65, 0, bz + 0.55), (-3.05, 0, bz), (-3.05, 0, bz - 1.3)], 5)
    prims += _tube("tail", tail, 0.15, 0.11, 0.05, 0.3)
    prims.append(_Ellipsoid("tuft", tuple(tail[-1] + [0, 0, -0.22]), (0.14, 0.14, 0.3), blend=0.08))
    return _Figure(prims, _colour_elephant, {"head": head, "bz": bz, "ears": ears, "feet": tops})


def _colour_elephant(fig: _Figure, v: np.ndarray, part: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Mottled grey, pinkish ear fronts, ivory tusks, pale toenails."""
    grey, dark = (150, 146, 142), (118, 114, 112)
    rgb = _mix(grey, dark, 0.5 + 0.35 * _noise(v, rng, 1.5))
    for s in (1, -1):
        # The ear's forward face (against its thin axis) is pinkish grey.
        ear = fig.info["ears"][s]
        normal = _frame(np.array(ear.axis))[:, 1]
        normal = normal if normal[0] > 0 else -normal
        q = (v - np.asarray(ear.centre)) @ _frame(np.array(ear.axis))
        rim = (q[:, 0] / ear.radii[0]) ** 2 + (q[:, 2] / ear.radii[2]) ** 2
        fwd = (part == "ear") & (np.sign(v[:, 1]) == s) & ((v - np.asarray(ear.centre)) @ normal > 0) & (rim < 0.7)
        rgb[fwd] = (168, 148, 144)
    _paint(rgb, part == "tusk", (236, 228, 204))
    _paint(rgb, part == "tuft", (70, 66, 64))
    # Three pale toenails on the front of each foot.
    feet = np.array([t[:2] for t in fig.info["feet"]])
    near = feet[np.argmin(((v[:, None, :2] - feet[None]) ** 2).sum(axis=2), axis=1)]
    phi = np.arctan2(v[:, 1] - near[:, 1], v[:, 0] - near[:, 0])
    nails = (part == "foot") & (v[:, 2] > 0.05) & (v[:, 2] < 0.4) & (np.abs(phi) < 0.9)
    nails &= np.cos(2.0 * np.pi * phi / 0.6) > 0.2
    rgb[nails] = (200, 194, 184)
    _paint(rgb, part == "eye", _EYE)
    return rgb


# --------------------------------------------------------------------------- rhino


def _rhino(child: bool) -> _Figure:
    """Rhino: heavy body, short legs, a big front horn and a smaller second one."""
    hs, ls = (1.3, 0.85) if child else (1.0, 1.0)
    bz = 1.5 * ls + 1.75
    prims: list[_Prim] = [
        _Ellipsoid("body", (0.0, 0.0, bz), (3.1, 1.6, 1.75)),
        _Ellipsoid("body", (1.3, 0.0, bz + 0.55), (1.4, 1.45, 1.35), blend=0.8),  # shoulder hump
        _Ellipsoid("body", (-1.7, 0.0, bz + 0.15), (1.35, 1.5, 1.5), blend=0.7),
    ]
    prims += _legs(
        _four(1.85, -1.95, 0.95, bz - 0.5, bz - 0.5),
        knee_z=0.95 * ls,
        ankle_z=0.45,
        radii=(0.85, 0.68, 0.66),
        foot="pad",
        foot_r=0.7,
        knee_dx=(0.05, -0.15),
        hind_scale=1.15,
        blend=0.6,
    )
    head = _Head((3.55 + 0.2 * hs, 0.0, bz + 0.05), _deg(-25), hs)
    prims += [
        _Ellipsoid("head", head.p(0, 0, 0), (1.3 * hs, 0.82 * hs, 0.85 * hs), axis=head.axis, blend=0.7),
        _Ellipsoid("head", head.p(1.0, 0, -0.1), (0.75 * hs, 0.62 * hs, 0.62 * hs), axis=head.axis, blend=0.4),
    ]
    big = 1.0 if not child else 0.5
    horn = _bezier([head.p(1.35, 0, 0.3), head.p(1.65, 0, 0.75 + 0.8 * big), head.p(1.3, 0, 0.9 + 1.6 * big)], 6)
    prims += _tube("horn", horn, 0.38 * hs, 0.05, 0.05, 0.15)
    horn2 = [head.p(0.6, 0, 0.45), head.p(0.5, 0, 0.85 + 0.75 * big)]
    prims.append(_RoundCone("horn", horn2[0], horn2[1], 0.3 * hs, 0.05, 0.12))
    for s in (1, -1):
        prims.append(
            _Ellipsoid(
                "ear",
                head.p(-1.1, 0.55 * s, 0.75),
                (0.36 * hs, 0.15 * hs, 0.2 * hs),
                axis=(-0.2, 0.7 * s, 1.0),
                blend=0.15,
            )
        )
    prims += _eyes(prims, head, 0.2, 0.62, 0.28, 0.1)
    tail = _bezier([(-2.95, 0, bz + 0.5), (-3.35, 0, bz + 0.1), (-3.3, 0, bz - 0.7)], 4)
    prims += _tube("tail", tail, 0.15, 0.11, 0.05, 0.3)
    prims.append(_Ellipsoid("tuft", tuple(tail[-1] + [0, 0, -0.2]), (0.13, 0.13, 0.25), blend=0.08))
    return _Figure(prims, _colour_rhino, {"head": head, "bz": bz})


def _colour_rhino(fig: _Figure, v: np.ndarray, part: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Brown-grey skin, lighter horns, darker feet."""
    skin, dark = (122, 112, 102), (98, 90, 84)
    rgb = _mix(skin, dark, 0.5 + 0.35 * _noise(v, rng, 1.4))
    horn = part == "horn"
    rgb[horn] = _mix((178, 164, 140), (205, 194, 170), 0.5 + 0.3 * _noise(v, rng, 0.8))[horn]
    _paint(rgb, part == "tuft", (60, 54, 50))
    _paint(rgb, (part == "foot") & (v[:, 2] < 0.35), (84, 78, 72))
    _paint(rgb, part == "eye", _EYE)
    return rgb


_BUILDERS: dict[str, Callable[[bool], _Figure]] = {
    "giraffe": _giraffe,
    "zebra": _zebra,
    "lion": lambda child: _big_cat(child, tiger=False),
    "tiger": lambda child: _big_cat(child, tiger=True),
    "elephant": _elephant,
    "rhino": _rhino,
}


# --------------------------------------------------------------------------- meshing


def _sample_field(prims: list[_Prim], h: float) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance of the smooth union on a grid of spacing h, cut flat at z = 0.

    Returns:
        (nx, ny, nz) float64 field, positive outside, with at least two positive layers
        on every side, and the (3,) design-unit position of index (0, 0, 0).
    """
    lo = np.min([p.bounds()[0] for p in prims], axis=0) - 3 * h
    hi = np.max([p.bounds()[1] for p in prims], axis=0) + 3 * h
    lo[2] = -2.5 * h
    axes = [lo[i] + h * np.arange(int(np.ceil((hi[i] - lo[i]) / h)) + 1) for i in range(3)]
    field = np.full([len(a) for a in axes], 1e3)
    for p in prims:
        plo, phi = p.bounds()
        pad = p.blend + 2 * h
        sl = tuple(
            slice(int(np.searchsorted(a, plo[i] - pad)), int(np.searchsorted(a, phi[i] + pad)))
            for i, a in enumerate(axes)
        )
        x = axes[0][sl[0], None, None]
        y = axes[1][None, sl[1], None]
        z = axes[2][None, None, sl[2]]
        field[sl] = _smin(field[sl], p.sdf(x, y, z), p.blend)
    field = np.maximum(field, -axes[2][None, None, :])  # flat soles on the ground plane
    # Keep samples off the level set so no two marching-cubes vertices coincide.
    eps = 1e-3 * h
    field[(field >= 0) & (field < eps)] = eps
    field[(field < 0) & (field > -eps)] = -eps
    return field, lo


def _count_pieces(n_verts: int, faces: np.ndarray) -> int:
    """Number of vertex-connected pieces of a triangle mesh."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    rows = np.concatenate([faces[:, 0], faces[:, 1]])
    cols = np.concatenate([faces[:, 1], faces[:, 2]])
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_verts, n_verts))
    return int(connected_components(graph, directed=False)[0])


def _signed_volume(verts: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _mesh_figure(name: str, fig: _Figure, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes on the figure's field: (n, 3) design-unit vertices, (m, 3) faces, CCW.

    Raises:
        RuntimeError: if a part (an ear, a horn tip) came out detached or thinner than
            the grid resolves; that is a bug in the figure's layout, not in the input.
    """
    from skimage.measure import marching_cubes

    field, origin = _sample_field(fig.prims, h)
    verts, faces, _, _ = marching_cubes(field, level=0.0, spacing=(h, h, h))
    verts = verts + origin
    faces = faces.astype(np.int64)
    pieces = _count_pieces(len(verts), faces)
    if pieces != 1:
        raise RuntimeError(f"animal {name!r}: surface has {pieces} pieces at grid step {h:.4f} (expected 1)")
    if _signed_volume(verts, faces) < 0:
        faces = faces[:, ::-1].copy()
    if len(faces) > _MAX_FACES:
        verts, faces = _decimate(verts, faces)
        # Quadric placement drifts sole vertices by microns; put them back on the ground.
        verts[np.abs(verts[:, 2]) < 0.02 * h, 2] = 0.0
    return verts, faces


def _decimate(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The figure decimated to about _MAX_FACES faces (synthgen.assets.meshlab.decimate)."""
    from synthgen.assets.meshlab import decimate, import_pymeshlab

    pymeshlab = import_pymeshlab()
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=verts, face_matrix=faces.astype(np.int32)))
    decimate(ms, _MAX_FACES)
    m = ms.current_mesh()
    return np.asarray(m.vertex_matrix(), dtype=np.float64), np.asarray(m.face_matrix(), dtype=np.int64)


def _design_height(prims: list[_Prim]) -> float:
    return float(np.max([p.bounds()[1][2] for p in prims]))


def build_animal(name: str) -> AssetMesh:
    """Build one animal figurine.

    Args:
        name: one of `ANIMAL_NAMES`, e.g. "zebra_child".

    Returns:
        A vertex-coloured, watertight `AssetMesh` in metres, +z up, facing +x,
        centred on its bounding-box centre.

    Raises:
        ValueError: if `name` is not in `ANIMAL_NAMES`.
    """
    if name not in ANIMAL_NAMES:
        raise ValueError(f"unknown animal {name!r} (expected one of {', '.join(ANIMAL_NAMES)})")
    species, age = name.split("_")
    fig = _BUILDERS[species](age == "child")
    target = _HEIGHT_M[name]
    scale = target / _design_height(fig.prims)  # metres per design unit (approximate)
    h = _VOXEL_M * (target / 0.10) ** 0.4 / scale
    verts, faces = _mesh_figure(name, fig, h)
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    dist = np.stack([p.sdf(verts[:, 0], verts[:, 1], verts[:, 2]) for p in fig.prims], axis=1)
    part = np.array([p.part for p in fig.prims])[np.argmin(dist, axis=1)]
    rgb = fig.colour(fig, verts, part, rng)
    # Eyes are painted dots a little wider than the eye bead, so they always show.
    eyes = [p for p in fig.prims if p.part == "eye"]
    eye_d = np.min([p.sdf(verts[:, 0], verts[:, 1], verts[:, 2]) for p in eyes], axis=0)
    rgb[eye_d < 0.5 * h] = _EYE
    colours = np.clip(np.round(rgb), 0, 255).astype(np.uint8)
    verts = verts * (target / np.ptp(verts[:, 2]))
    verts = verts - (verts.min(axis=0) + verts.max(axis=0)) / 2.0
    return AssetMesh(verts, faces, vertex_colors=colours)
