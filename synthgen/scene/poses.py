"""Eq. 3.12 in-view pose sampling, verified on the silhouette, and collision-free placement.

Eq. 3.12 bounds the translation t = (x, y, z) of p = [R|t]:
    d_zmin <= z <= d_zmax,  -d_x <= x <= d_x,  -d_y <= y <= d_y,  R unrestricted.
`box` mode takes those bounds literally from the scene. `frustum` mode (the default)
derives them from K, the image size and the object: z from d_zmin (the nearest depth at
which the object, centred, is fully in view whatever its rotation) to d_zmax (the
depth at which its diameter still spans `min_diameter_px` pixels; with z_far: shared,
the nearest such depth of the scene's classes, Eq. 3.12's one d_zmax) unless z is given,
and lateral bounds that grow with z: the model origin projects inside the image. In
both modes the bounds only propose; a pose is accepted when its rasterised silhouette
has in_view_fract >= min_in_view (docs/architecture.md, "Eq. 3.12").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from synthgen.assets.facts_cache import cached_fact, mesh_digest
from synthgen.assets.measure import CollisionMeshError, CollisionProxy, collision_proxy, mesh_diameter
from synthgen.core.geometry import random_rotations
from synthgen.core.silhouette import NEAR_PLANE, silhouette
from synthgen.scene.config import CameraConfig, ConfigError, PoseConfig

__all__ = [
    "CollisionMeshError",
    "ObjectGeometry",
    "PlacedObject",
    "PoseSamplingError",
    "TranslationBounds",
    "check_scene_feasible",
    "object_geometry",
    "objects_interpenetrate",
    "sample_in_view_pose",
    "sample_rng",
    "sample_scene_poses",
    "scene_translation_bounds",
    "shared_d_zmax",
    "translation_bounds",
]

_PROBE_ROTATIONS = 24
_BISECTIONS = 8
_PREFLIGHT_TRIES = 2  # whole scenes the crowding check tries before it calls a count infeasible


class PoseSamplingError(RuntimeError):
    """No acceptable pose was found within the attempt budget."""


@dataclass(frozen=True, eq=False)
class ObjectGeometry:
    """What the sampler needs of a class: welded mesh (metres) and its bounding radius.

    Attributes:
        radius: max distance of a vertex from the model origin (the bbox centre), metres.
        closed: watertight, consistently wound, outward normals (trimesh is_volume;
            enables back-face culling).
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    radius: float
    diameter: float
    closed: bool

    def collision_proxy(self) -> CollisionProxy:
        """The closed mesh this class's exact collision tests use, built once and cached.

        The mesh as is when manifold3d accepts it, else its trimesh repair, else its
        convex hull (synthgen.assets.measure.collision_proxy: conservative, and logged
        once per class); `collision_proxy().kind` records which.

        Raises:
            CollisionMeshError: not even the convex hull is a solid (recurs: not retried).
        """
        cached = self.__dict__.get("_collision_proxy")
        if cached is None:
            cached = collision_proxy(self.vertices, self.faces, self.name)
            self.__dict__["_collision_proxy"] = cached
        return cached

    def manifold(self):
        """The collision proxy as a manifold3d.Manifold (for exact intersection tests), cached."""
        return self.collision_proxy().manifold

    def inner_radius(self) -> float:
        """Radius of the largest ball about the model origin inside the collision proxy, metres.

        0 when the origin lies outside the proxy. Two objects whose inner balls overlap
        interpenetrate, whatever their rotations: the exact test need not run.
        """
        cached = self.__dict__.get("_inner_radius")
        if cached is None:
            digest = mesh_digest(self.vertices, self.faces)
            cached = float(cached_fact(digest, "inner_radius", self._measure_inner_radius))
            self.__dict__["_inner_radius"] = cached
        return cached

    def _measure_inner_radius(self) -> float:
        import trimesh

        proxy = self.collision_proxy()
        mesh = trimesh.Trimesh(proxy.vertices, proxy.faces, process=False)
        return max(0.0, float(trimesh.proximity.signed_distance(mesh, np.zeros((1, 3)))[0]))


def object_geometry(registry, name: str) -> ObjectGeometry:
    """ObjectGeometry of a registry class (mesh built or loaded on first use).

    Whether the mesh is a closed volume and its diameter are measured with trimesh once
    per mesh content, then read from the facts cache (synthgen.assets.facts_cache), so a
    fresh worker process does not import trimesh.
    """
    vertices, faces = registry.mesh(name).welded()
    digest = mesh_digest(vertices, faces)
    closed = bool(cached_fact(digest, "is_volume", lambda: _is_volume(vertices, faces)))
    diameter = float(cached_fact(digest, "diameter", lambda: mesh_diameter(vertices)))
    radius = float(np.linalg.norm(vertices, axis=1).max())
    # The metadata diameter is checked against the mesh by `synthgen assets build`.
    return ObjectGeometry(name, vertices, faces, radius, diameter, closed)


def _is_volume(vertices: np.ndarray, faces: np.ndarray) -> bool:
    """trimesh's is_volume: watertight, consistently wound, positive volume (outward normals)."""
    import trimesh

    return bool(trimesh.Trimesh(vertices, faces, process=False).is_volume)


@dataclass(frozen=True)
class PlacedObject:
    """One accepted pose: x_cam = R x_model + t (metres), with its silhouette counts."""

    name: str
    R: np.ndarray
    t: np.ndarray
    in_view_fract: float
    px_count_all: int
    attempts: int


def _half_fov_tangents(K: np.ndarray, width: int, height: int) -> tuple[float, float, float, float]:
    """tan of the angles from the optical axis to the image's left, right, top and bottom edges."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    return ((cx + 0.5) / fx, (width - 0.5 - cx) / fx, (cy + 0.5) / fy, (height - 0.5 - cy) / fy)


@dataclass(frozen=True)
class TranslationBounds:
    """Eq. 3.12 bounds for one class in one camera; metres.

    In box mode x and y are the literal bounds; in frustum mode they are None and the
    lateral bounds at depth z come from `lateral(z)`.
    """

    mode: str
    z: tuple[float, float]
    x: tuple[float, float] | None
    y: tuple[float, float] | None
    K: tuple[tuple[float, ...], ...]
    image_size: tuple[int, int]

    def lateral(self, z: float) -> tuple[tuple[float, float], tuple[float, float]]:
        """(x_lo, x_hi), (y_lo, y_hi) at depth z."""
        if self.mode == "box":
            return self.x, self.y  # type: ignore[return-value]
        K = np.asarray(self.K)
        left, right, top, bottom = _half_fov_tangents(K, *self.image_size)
        return (-left * z, right * z), (-top * z, bottom * z)

    def contains(self, t: np.ndarray, tol: float = 1e-9) -> bool:
        """Whether translation t lies within these bounds."""
        x, y, z = (float(v) for v in t)
        if not (self.z[0] - tol <= z <= self.z[1] + tol):
            return False
        (xl, xh), (yl, yh) = self.lateral(z)
        return xl - tol <= x <= xh + tol and yl - tol <= y <= yh + tol


def _d_zmin(geom: ObjectGeometry, K: np.ndarray, width: int, height: int) -> float:
    """Nearest depth at which the centred object is fully in view for any rotation.

    The bounding sphere of radius r centred on the optical axis is inside the view cone
    of half-angle theta when r <= z sin(theta); theta is the narrowest edge angle.
    """
    theta = min(np.arctan(t) for t in _half_fov_tangents(K, width, height))
    return max(geom.radius / np.sin(theta), geom.radius + NEAR_PLANE)


def _probe_in_view(
    geom: ObjectGeometry, t: np.ndarray, K: np.ndarray, size: tuple[int, int], enough: float = np.inf
) -> float:
    """Best in_view_fract over a fixed set of rotations at translation t (the first >= enough, if any).

    A feasibility probe only: when the object would span more than 256 px, camera and
    image are scaled down together (in_view_fract is a ratio, nearly scale-free), so
    probing a depth near the lens costs no more than any other.
    """
    rotations = random_rotations(np.random.default_rng(0), _PROBE_ROTATIONS)
    f = 0.5 * (K[0, 0] + K[1, 1])
    extent_px = f * 2 * geom.radius / max(t[2] - geom.radius, NEAR_PLANE)
    scale = min(1.0, 256.0 / extent_px, 256.0 / max(size))
    if scale < 1.0:
        K = K.copy()
        K[:2, :2] *= scale
        K[:2, 2] = (K[:2, 2] + 0.5) * scale - 0.5
        size = (max(1, round(size[0] * scale)), max(1, round(size[1] * scale)))
    best = 0.0
    for R in rotations:
        try:
            best = max(best, silhouette(geom.vertices, geom.faces, R, t, K, size, geom.closed).in_view_fract)
        except ValueError:
            continue
        if best >= enough:
            break
    return best


def _feasible_z_from(geom: ObjectGeometry, K: np.ndarray, size: tuple[int, int], min_in_view: float) -> float:
    """Smallest centred depth at which some probe rotation meets min_in_view (bisection)."""
    hi = _d_zmin(geom, K, *size)
    lo = geom.radius + NEAR_PLANE
    if _meets_at(geom, K, size, min_in_view, lo):
        return lo
    return _edge(lambda z: _meets_at(geom, K, size, min_in_view, z), ok=hi, bad=lo)


def _feasible_z_to(
    geom: ObjectGeometry, K: np.ndarray, size: tuple[int, int], min_in_view: float, z_ok: float
) -> float:
    """Largest centred depth at which some probe rotation meets min_in_view, given a depth z_ok that does.

    Far away an object covers no pixel centre at all (px_count_all 0) and is never
    accepted; the depth doubles until that happens, then bisection finds the edge.
    """
    lo, hi = z_ok, 2.0 * z_ok
    for _ in range(40):
        if not _meets_at(geom, K, size, min_in_view, hi):
            break
        lo, hi = hi, 2.0 * hi
    else:
        return hi
    return _edge(lambda z: _meets_at(geom, K, size, min_in_view, z), ok=lo, bad=hi)


def _meets_at(geom: ObjectGeometry, K: np.ndarray, size: tuple[int, int], min_in_view: float, z: float) -> bool:
    """Whether some probe rotation of the object centred at depth z meets min_in_view."""
    return _probe_in_view(geom, np.array([0, 0, z]), K, size, min_in_view) >= min_in_view


def _edge(meets, ok: float, bad: float) -> float:
    """Bisect between a depth that `meets` and one that does not (_BISECTIONS halvings); the last depth that meets."""
    for _ in range(_BISECTIONS):
        mid = 0.5 * (ok + bad)
        if meets(mid):
            ok = mid
        else:
            bad = mid
    return ok


def _raise_out_of_view_box(source: str, geom: ObjectGeometry, bounds: TranslationBounds, z: float) -> None:
    """Box mode: the literal x/y bounds keep the object out of view at depth z."""
    (xl, xh), (yl, yh) = bounds.lateral(z)
    left, right, top, bottom = _half_fov_tangents(np.asarray(bounds.K), *bounds.image_size)
    raise ConfigError(
        f"{source}: pose.x/pose.y: [{xl}, {xh}] x [{yl}, {yh}] keeps {geom.name!r} out of view "
        f"(at z = {z} m the image spans x in [{-left * z:.4f}, {right * z:.4f}] and "
        f"y in [{-top * z:.4f}, {bottom * z:.4f}] m; expected bounds that include points of that range)"
    )


def _own_d_zmax(pose: PoseConfig, camera: CameraConfig, geom: ObjectGeometry) -> float:
    """The depth at which the class's diameter still spans pose.min_diameter_px pixels."""
    K = camera.K_array
    return 0.5 * (K[0, 0] + K[1, 1]) * geom.diameter / pose.min_diameter_px


def shared_d_zmax(pose: PoseConfig, camera: CameraConfig, geometries: dict[str, ObjectGeometry]) -> float | None:
    """Eq. 3.12's one d_zmax for every class (pose.z_far: shared), else None.

    The nearest of the classes' own far depths, so every object still spans
    min_diameter_px; None when pose.z is given or z_far is per_class.
    """
    if pose.z is not None or pose.z_far != "shared" or not geometries:
        return None
    return min(_own_d_zmax(pose, camera, g) for g in geometries.values())


def scene_translation_bounds(
    pose: PoseConfig, camera: CameraConfig, geometries: dict[str, ObjectGeometry], source: str = "<scene>"
) -> dict[str, TranslationBounds]:
    """Eq. 3.12 bounds of each class of a scene (`translation_bounds`, with z_far resolved)."""
    d_zmax = shared_d_zmax(pose, camera, geometries)
    return {n: translation_bounds(pose, camera, g, source, d_zmax) for n, g in geometries.items()}


def translation_bounds(
    pose: PoseConfig,
    camera: CameraConfig,
    geom: ObjectGeometry,
    source: str = "<scene>",
    d_zmax_shared: float | None = None,
) -> TranslationBounds:
    """Eq. 3.12 bounds of one class, checked for feasibility before any work.

    Args:
        d_zmax_shared: the far depth of every class when pose.z_far is shared
            (`shared_d_zmax`); None gives the class its own far depth.

    Raises:
        ConfigError: when no pose in the bounds can meet min_in_view; the message gives
            the feasible range.
    """
    K = camera.K_array
    size = (camera.width, camera.height)
    fx = 0.5 * (K[0, 0] + K[1, 1])
    d_zmin = _d_zmin(geom, K, *size)
    if pose.z is None and d_zmax_shared is not None:
        if d_zmax_shared < d_zmin:
            raise ConfigError(
                f"{source}: pose.z_far: shared leaves no depth for {geom.name!r}: it is fully in view from "
                f"z >= {d_zmin:.4f} m, beyond the shared far depth {d_zmax_shared:.4f} m, where the scene's "
                f"smallest class still spans min_diameter_px {pose.min_diameter_px} (expected a smaller "
                f"pose.min_diameter_px, pose.z_far: per_class, or pose.z)"
            )
        z = (d_zmin, d_zmax_shared)
    elif pose.z is None:
        d_zmax = _own_d_zmax(pose, camera, geom)
        if d_zmax < d_zmin:
            raise ConfigError(
                f"{source}: pose.min_diameter_px: {pose.min_diameter_px} leaves no depth for {geom.name!r}: "
                f"fully in view from z >= {d_zmin:.4f} m, where its diameter spans only "
                f"{fx * geom.diameter / d_zmin:.1f} px (expected min_diameter_px <= "
                f"{fx * geom.diameter / d_zmin:.1f}, or give pose.z)"
            )
        z = (d_zmin, d_zmax)
    else:
        z = pose.z
    bounds = TranslationBounds(pose.mode, z, pose.x, pose.y, camera.K, size)
    # Feasibility: the most favourable point of the bounds must admit some in-view pose.
    z_probe = z[1]
    (xl, xh), (yl, yh) = bounds.lateral(z_probe)
    t_probe = np.array([np.clip(0.0, xl, xh), np.clip(0.0, yl, yh), z_probe])
    if _probe_in_view(geom, t_probe, K, size, pose.min_in_view) >= pose.min_in_view:
        return bounds
    if (t_probe[0] != 0 or t_probe[1] != 0) and _probe_in_view(
        geom, np.array([0, 0, z_probe]), K, size, pose.min_in_view
    ) >= (pose.min_in_view):
        _raise_out_of_view_box(source, geom, bounds, z_probe)
    if pose.mode == "frustum" and _probe_in_view(geom, np.array([0, 0, z[0]]), K, size, pose.min_in_view) >= (
        pose.min_in_view
    ):
        return bounds  # the far end is too far, the near end is not: proposals beyond are rejected
    # The probe failed: find the depths at which the centred object can meet min_in_view.
    # Near the lens it overflows the image; far away it covers no pixel at all.
    z_from = _feasible_z_from(geom, K, size, pose.min_in_view)
    centred_ok = _probe_in_view(geom, np.array([0, 0, z_from]), K, size, pose.min_in_view) >= pose.min_in_view
    if not centred_ok:
        raise ConfigError(
            f"{source}: pose.min_in_view: {pose.min_in_view} cannot be met by {geom.name!r} (diameter "
            f"{geom.diameter:.4f} m) at any depth in this {size[0]}x{size[1]} camera: it covers no pixel even "
            f"where it first fits in the image, z = {z_from:.4f} m (expected a larger image or focal length)"
        )
    z_to = _feasible_z_to(geom, K, size, pose.min_in_view, z_from)
    feasible = f"min_in_view {pose.min_in_view} can be met only for z in [{z_from:.4f}, {z_to:.4f}] m"
    if z[1] < z_from:
        raise ConfigError(
            f"{source}: pose.z: [{z[0]}, {z[1]}] is too near for {geom.name!r} (diameter {geom.diameter:.4f} m): "
            f"{feasible}; it is fully in view from z >= {d_zmin:.4f} m "
            f"(expected a z range reaching beyond {z_from:.4f} m, within [{z_from:.4f}, {z_to:.4f}])"
        )
    if z[0] > z_to:
        raise ConfigError(
            f"{source}: pose.z: [{z[0]}, {z[1]}] is too far for {geom.name!r} (diameter {geom.diameter:.4f} m): "
            f"beyond z = {z_to:.4f} m it covers no pixel of the {size[0]}x{size[1]} image; {feasible} "
            f"(expected a z range reaching below {z_to:.4f} m, within [{z_from:.4f}, {z_to:.4f}])"
        )
    if pose.mode == "box":
        # Some depth of the range works for a centred object, so the lateral bounds keep it out.
        z_probe = float(np.clip(z_to, *z))
        (xl, xh), (yl, yh) = bounds.lateral(z_probe)
        t_probe = np.array([np.clip(0.0, xl, xh), np.clip(0.0, yl, yh), z_probe])
        if _probe_in_view(geom, t_probe, K, size, pose.min_in_view) < pose.min_in_view:
            _raise_out_of_view_box(source, geom, bounds, z_probe)
    return bounds  # part of the z range is too far, part is not: proposals there are rejected


def sample_rng(seed: int, shard: int, index: int) -> np.random.Generator:
    """The generator of one sample, from (dataset seed, shard index, sample index)."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(shard, index)))


def _propose_translation(rng: np.random.Generator, bounds: TranslationBounds) -> np.ndarray:
    z = rng.uniform(*bounds.z)
    (xl, xh), (yl, yh) = bounds.lateral(z)
    return np.array([rng.uniform(xl, xh), rng.uniform(yl, yh), z])


def sample_in_view_pose(
    rng: np.random.Generator,
    geom: ObjectGeometry,
    bounds: TranslationBounds,
    min_in_view: float,
    rotation: str = "uniform",
    max_attempts: int = 200,
    accept=None,
) -> PlacedObject:
    """Draw poses inside the bounds until one meets min_in_view on its silhouette.

    Args:
        accept: optional predicate (R, t) -> bool applied before the silhouette test
            (used for collision checks against objects already placed).

    Raises:
        PoseSamplingError: after max_attempts rejected proposals.
    """
    K = np.asarray(bounds.K)
    for attempt in range(1, max_attempts + 1):
        t = _propose_translation(rng, bounds)
        R = random_rotations(rng) if rotation == "uniform" else np.eye(3)
        if accept is not None and not accept(R, t):
            continue
        try:
            sil = silhouette(geom.vertices, geom.faces, R, t, K, bounds.image_size, geom.closed)
        except ValueError:
            continue
        if sil.px_count_all > 0 and sil.in_view_fract >= min_in_view:
            return PlacedObject(geom.name, R, t, sil.in_view_fract, sil.px_count_all, attempt)
    raise PoseSamplingError(
        f"no pose of {geom.name!r} met min_in_view {min_in_view} (and no collision) in {max_attempts} attempts "
        f"within z in [{bounds.z[0]:.4f}, {bounds.z[1]:.4f}] m; widen pose.z, lower the object count "
        f"or raise pose.max_attempts"
    )


def objects_interpenetrate(
    a: ObjectGeometry, Ra: np.ndarray, ta: np.ndarray, b: ObjectGeometry, Rb: np.ndarray, tb: np.ndarray,
    exact: bool = True,
) -> bool:  # fmt: skip
    """Whether two posed objects overlap in volume.

    Bounding spheres that do not meet settle it at once; otherwise the exact answer is
    the volume of the boolean intersection (manifold3d) of the classes' collision proxies
    (ObjectGeometry.collision_proxy: the mesh itself when it is manifold, else its repair,
    else its convex hull, so non-manifold scans work too), above 1e-12 m^3 (a thousandth
    of a cubic millimetre: touching is allowed). With exact=False the bounding-sphere test
    alone decides (conservative).

    Raises:
        CollisionMeshError: a class's mesh cannot be intersected even through its proxy.
    """
    distance = float(np.linalg.norm(np.asarray(ta) - np.asarray(tb)))
    if distance >= a.radius + b.radius:
        return False
    if not exact:
        return True
    if _ball_overlap_volume(a.inner_radius(), b.inner_radius(), distance) > 1e-11:
        return True  # the balls inside both proxies overlap by more than the exact test's tolerance
    pa, pb = a.collision_proxy(), b.collision_proxy()
    try:
        ma = pa.manifold.transform(np.hstack([Ra, np.reshape(ta, (3, 1))]))
        mb = pb.manifold.transform(np.hstack([Rb, np.reshape(tb, (3, 1))]))
        volume = (ma ^ mb).volume()
    except Exception as exc:  # manifold3d.ManifoldError
        raise CollisionMeshError(
            f"classes {a.name!r} ({pa.kind}) and {b.name!r} ({pb.kind}): exact collision test failed "
            f"({type(exc).__name__}: {exc}); fix the meshes or set pose.collision: sphere"
        ) from exc
    return volume > 1e-12


def _ball_overlap_volume(r1: float, r2: float, d: float) -> float:
    """Volume (m^3) common to balls of radii r1, r2 (metres) whose centres are d apart."""
    if d >= r1 + r2:
        return 0.0
    if d <= abs(r1 - r2):
        return 4.0 / 3.0 * np.pi * min(r1, r2) ** 3
    return float(np.pi * (r1 + r2 - d) ** 2 * (d * d + 2 * d * (r1 + r2) - 3 * (r1 - r2) ** 2) / (12 * d))


def sample_scene_poses(
    rng: np.random.Generator,
    geometries: dict[str, ObjectGeometry],
    bounds: dict[str, TranslationBounds],
    classes: tuple[str, ...],
    count: tuple[int, int],
    pose: PoseConfig,
) -> list[PlacedObject]:
    """Poses of all objects of one image: count drawn in [min, max], classes chosen
    without replacement while there are enough of them (one of each toy), with
    replacement beyond (identical dice), each placed in view and collision-free.
    """
    n = int(rng.integers(count[0], count[1] + 1))
    if n <= len(classes):
        chosen = [classes[i] for i in rng.permutation(len(classes))[:n]]
    else:
        chosen = [classes[i] for i in rng.integers(0, len(classes), n)]
    placed: list[PlacedObject] = []
    for name in chosen:
        geom = geometries[name]

        def free(R, t, geom=geom):
            return not any(
                objects_interpenetrate(geom, R, t, geometries[p.name], p.R, p.t, pose.collision == "mesh")
                for p in placed
            )

        placed.append(
            sample_in_view_pose(rng, geom, bounds[name], pose.min_in_view, pose.rotation, pose.max_attempts, free)
        )
    return placed


class ScenePoseSampler:
    """Eq. 3.12 object poses for the images of one scene, seeded per (seed, shard, index).

    Builds each class's geometry and bounds once (and checks feasibility then, before
    any work); `sample(shard, index)` is then a pure function of its arguments.
    """

    def __init__(self, config, registry=None):
        from synthgen.assets.registry import load_registry

        self.config = config
        self.registry = registry if registry is not None else load_registry(config.objects.asset_dirs)
        self.registry.check_unique_ids(config.objects.classes, config.source)
        self.geometries = {n: object_geometry(self.registry, n) for n in config.objects.classes}
        self.bounds = scene_translation_bounds(config.pose, config.camera, self.geometries, config.source)

    def sample(self, shard: int, index: int, seed: int | None = None) -> list[PlacedObject]:
        """Poses of all objects of sample `index` of `shard`."""
        rng = sample_rng(self.config.seed if seed is None else seed, shard, index)
        return sample_scene_poses(
            rng, self.geometries, self.bounds, self.config.objects.classes, self.config.objects.count,
            self.config.pose,
        )  # fmt: skip


def check_scene_feasible(config, registry=None) -> ScenePoseSampler:
    """Check, before any render, that a scene's objects can be placed at all.

    Builds the ScenePoseSampler (each class's Eq. 3.12 bounds are checked then, see
    `translation_bounds`) and places objects.count's maximum in one scene, in view and
    collision-free, within pose.max_attempts per object: the largest classes first,
    cycling through the classes when there are fewer classes than objects. A scene that
    fails _PREFLIGHT_TRIES such tries would fail images of the render the same way.

    Returns:
        The ScenePoseSampler built for the check.

    Raises:
        ConfigError: an infeasible pose section, or objects.count beyond what fits; the
            message gives the count that was placed and the fields to change.
    """
    sampler = ScenePoseSampler(config, registry)
    geometries, pose = sampler.geometries, config.pose
    n = config.objects.count[1]
    by_size = sorted(config.objects.classes, key=lambda name: -geometries[name].radius)
    chosen = [by_size[i % len(by_size)] for i in range(n)]
    rng = np.random.default_rng(np.random.SeedSequence(config.seed, spawn_key=(2**32 - 1,)))
    # Bounding spheres first: cheap, and stricter than the mesh test, so a scene they
    # place is placeable; the exact test (pose.collision: mesh) only when they do not.
    exact_tries = _PREFLIGHT_TRIES if pose.collision == "mesh" else 0
    most = 0
    for exact in [False] * _PREFLIGHT_TRIES + [True] * exact_tries:
        placed: list[PlacedObject] = []
        try:
            for name in chosen:
                geom = geometries[name]

                def free(R, t, geom=geom, exact=exact, placed=placed):
                    return not any(
                        objects_interpenetrate(geom, R, t, geometries[p.name], p.R, p.t, exact) for p in placed
                    )

                placed.append(
                    sample_in_view_pose(rng, geom, sampler.bounds[name], pose.min_in_view, pose.rotation,
                                        pose.max_attempts, free)
                )  # fmt: skip
        except PoseSamplingError:
            most = max(most, len(placed))
            continue
        return sampler
    z = sampler.bounds[chosen[most]].z
    classes = ", ".join(repr(c) for c in dict.fromkeys(chosen))
    fewer = f"objects.count max <= {most}" if most else "a smaller object or a larger image"
    raise ConfigError(
        f"{config.source}: objects.count: {list(config.objects.count)}: only {most} of {n} objects ({classes}) "
        f"could be placed in view (min_in_view {pose.min_in_view}) and without collision in z "
        f"[{z[0]:.4f}, {z[1]:.4f}] m, in {_PREFLIGHT_TRIES} tries of pose.max_attempts {pose.max_attempts} "
        f"per object (expected {fewer}, a wider pose.z, or a larger pose.max_attempts)"
    )
