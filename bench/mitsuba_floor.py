"""Bare kept-scene Mitsuba: the floor our Mitsuba backend is measured against.

    .venv/bin/python -m bench.mitsuba_floor [--images 12] [--count 1 5]

The least work Mitsuba needs for our images, written as plainly as it can be:

- one scene built once, holding, per mesh, as many copies as the specs ever need (known
  up front: an advantage the real backend does not have), and one sphere emitter per
  light slot, plus the constant ambient;
- per image, through `mi.traverse`: each used copy's vertex positions and normals, each
  light's position, radius and radiance, the ambient; unused copies are moved behind
  the camera, unused lights get sampling weight 0;
- the path integrator at the spec's spp into an RGBA film, and one 1-spp `aov` pass
  (position, shape_index) on the same scene, both read back to numpy.

What it leaves out, and the backend must do: material jitter (a re-coloured texture per
instance), per-instance roughness and specular, per-image intrinsics, point lights for
lights the camera could see, instance ids from shape ids, error checks. Same meshes,
same textures, same BSDF type, same resolution, spp and object count as the backend.

`compare` measures the floor and our backend interleaved, image by image, on dice
specs; `end_to_end` times a whole `synthgen render` run against `floor_seconds` on the
same specs. The floor is a floor for one class: it parks every copy it will ever need in
the one scene, and Mitsuba rebuilds the BVH of every shape in a scene on any change, so
on bench/render.py's seven-class scene its parked toy copies would make it slower than
the backend it bounds. That benchmark therefore reports shares, not floor ratios.
"""

from __future__ import annotations

import argparse
import math
import tarfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]

BEHIND = (0.0, 0.0, -10.0)


def _mesh(mi, name: str, mesh, bsdf):
    """A Mitsuba mesh of `mesh` (synthgen.assets.mesh.AssetMesh), parked behind the camera."""
    props = mi.Properties()
    props["bsdf"] = bsdf
    out = mi.Mesh(name, len(mesh.vertices), len(mesh.faces), props=props, has_vertex_normals=True,
                  has_vertex_texcoords=mesh.uv is not None)  # fmt: skip
    params = mi.traverse(out)
    params["vertex_positions"] = mi.Float(np.tile(np.float32(BEHIND), len(mesh.vertices)))
    params["faces"] = mi.UInt32(mesh.faces.astype(np.uint32).ravel())
    params["vertex_normals"] = mi.Float(np.tile(np.float32([0, 0, 1]), len(mesh.vertices)))
    if mesh.uv is not None:
        uv = np.stack([mesh.uv[:, 0], 1.0 - mesh.uv[:, 1]], axis=1).astype(np.float32)
        params["vertex_texcoords"] = mi.Float(uv.ravel())
    params.update()
    if mesh.texture is None and mesh.vertex_colors is not None:
        linear = (mesh.vertex_colors / 255.0) ** 2.2
        # numpy, not mi.Float: add_attribute copies a JIT array one element per kernel
        out.add_attribute("vertex_color", 3, linear.astype(np.float32).ravel())
    return out


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (no welding across UV seams: the cost is what matters here)."""
    corners = vertices[faces]
    face_n = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    out = np.zeros_like(vertices)
    for i in range(3):
        np.add.at(out, faces[:, i], face_n)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-30)


class BareKeptScene:
    """The floor: a scene for `specs` built once, then `render(spec)` per image."""

    def __init__(self, specs: list, variant: str = "llvm_ad_rgb"):
        import mitsuba as mi

        from synthgen.assets.mesh import load_asset_mesh

        mi.set_variant(variant)
        self.mi = mi
        cam = specs[0].camera
        fx = cam.K_array[0, 0]
        self.meshes: dict[str, object] = {}
        self.normals: dict[str, np.ndarray] = {}
        copies: dict[str, int] = {}
        for spec in specs:
            need: dict[str, int] = {}
            for obj in spec.objects:
                need[obj.mesh_folder] = need.get(obj.mesh_folder, 0) + 1
            for folder, n in need.items():
                copies[folder] = max(copies.get(folder, 0), n)
        self.lights = max(len(s.lights) for s in specs)
        scene: dict = {"type": "scene", "ambient": {"type": "constant", "radiance": {"type": "rgb", "value": 0.1}}}
        self.slots: dict[str, list[str]] = {}
        for folder, n in copies.items():
            mesh = load_asset_mesh(Path(folder) / "mesh.ply")
            self.meshes[folder] = mesh
            self.normals[folder] = _vertex_normals(mesh.vertices, mesh.faces)
            if mesh.texture is not None:
                linear = ((mesh.texture / 255.0) ** 2.2).astype(np.float32)
                base = {"type": "bitmap", "bitmap": mi.Bitmap(linear), "raw": True}
            else:
                base = {"type": "mesh_attribute", "name": "vertex_color"}
            self.slots[folder] = []
            for _ in range(n):
                name = f"m{sum(len(v) for v in self.slots.values())}"
                bsdf = mi.load_dict({"type": "principled", "base_color": base, "roughness": 0.6, "specular": 0.25})
                scene[name] = _mesh(mi, name, mesh, bsdf)
                self.slots[folder].append(name)
        for i in range(self.lights):
            scene[f"l{i}"] = {"type": "sphere", "center": list(BEHIND), "radius": 1e-3,
                              "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 0.0}},
                              "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.0}}}  # fmt: skip
        self.scene = mi.load_dict(scene)
        self.params = mi.traverse(self.scene)

        def sensor(exact: bool):
            film = {"type": "hdrfilm", "width": cam.width, "height": cam.height, "pixel_format": "rgba"}
            if exact:
                film["rfilter"] = {"type": "box"}
            return mi.load_dict({
                "type": "perspective", "fov": math.degrees(2 * math.atan(cam.width / (2 * fx))), "fov_axis": "x",
                "to_world": mi.ScalarTransform4f().scale([-1, -1, 1]), "film": film,
                "sampler": {"type": "stratified", "sample_count": 1, "jitter": False} if exact
                else {"type": "independent"},
            })  # fmt: skip

        self.rgb_sensor, self.exact_sensor = sensor(False), sensor(True)
        self.path = mi.load_dict({"type": "path", "max_depth": 6, "hide_emitters": True})
        self.aov = mi.load_dict({"type": "aov", "aovs": "p:position,s:shape_index"})
        self.count = 0

    def render(self, spec) -> tuple[np.ndarray, np.ndarray]:
        """(RGBA, position + shape_index) of one spec."""
        mi, params = self.mi, self.params
        used: dict[str, int] = {}
        for obj in spec.objects:
            j = used.get(obj.mesh_folder, 0)
            used[obj.mesh_folder] = j + 1
            name, mesh = self.slots[obj.mesh_folder][j], self.meshes[obj.mesh_folder]
            R = obj.R_array
            positions = mesh.vertices @ R.T + obj.t_array
            params[f"{name}.vertex_positions"] = mi.Float(positions.astype(np.float32).ravel())
            normals = self.normals[obj.mesh_folder] @ R.T
            params[f"{name}.vertex_normals"] = mi.Float(normals.astype(np.float32).ravel())
        for folder, names in self.slots.items():
            for name in names[used.get(folder, 0) :]:
                n = len(self.meshes[folder].vertices)
                params[f"{name}.vertex_positions"] = mi.Float(np.tile(np.float32(BEHIND), n))
        for i in range(self.lights):
            light = spec.lights[i] if i < len(spec.lights) else None
            if light is None:
                params[f"l{i}.emitter.sampling_weight"] = 0.0
                continue
            r = light.radius_m
            radiance = light.power_w / (4 * math.pi) * np.asarray(light.color) / (math.pi * r * r)
            params[f"l{i}.emitter.sampling_weight"] = 1.0
            params[f"l{i}.emitter.radiance.value"] = mi.Color3f(radiance.tolist())
            params[f"l{i}.to_world"] = mi.Transform4f().translate(list(light.position)).scale(r)
        params["ambient.radiance.value"] = mi.Color3f(float(spec.ambient))
        params.update()
        self.count += 1
        rgba = np.array(mi.render(self.scene, sensor=self.rgb_sensor, integrator=self.path,
                                  spp=spec.render.samples, seed=self.count))  # fmt: skip
        ids = np.array(mi.render(self.scene, sensor=self.exact_sensor, integrator=self.aov, spp=1))
        return rgba, ids


def floor_seconds(specs: list, variant: str = "llvm_ad_rgb", warmup: int = 1) -> list[float]:
    """Seconds per image (update + both renders + read-back) for `specs[warmup:]`.

    The process's allocator is set as synthgen render's workers set theirs (core.memory),
    so both sides of a comparison run under the same malloc settings.
    """
    from synthgen.core.memory import keep_freed_pages

    keep_freed_pages()
    floor = BareKeptScene(specs, variant)
    times = []
    for n, spec in enumerate(specs):
        start = time.perf_counter()
        floor.render(spec)
        if n >= warmup:
            times.append(time.perf_counter() - start)
    return times


def dice_specs(images: int, count: tuple[int, int], seed_shard: int = 0) -> list:
    """`images` SceneSpecs of scenes/dice.yaml (fast preset) with `count` dice."""
    from dataclasses import replace

    from synthgen.scene.config import load_scene_config
    from synthgen.scene.sampler import SceneSampler

    base = load_scene_config(REPO / "scenes" / "dice.yaml")
    config = replace(base, objects=replace(base.objects, count=count))
    sampler = SceneSampler(config)
    return [sampler.sample(seed_shard, i) for i in range(images)]


def _rebuilt_seconds(renderer, spec) -> float:
    """Our backend with the scene rebuilt for this image (the path scalar variants take):
    the baseline the kept scene replaced."""
    from synthgen.render.mitsuba import _load_mesh, camera_geometry

    start = time.perf_counter()
    datas = [_load_mesh(o.mesh_folder, o.class_name) for o in spec.objects]
    renderer._render_rebuilt(spec, datas, camera_geometry(spec.camera), int(spec.render.samples))
    return time.perf_counter() - start


def compare(count: tuple[int, int], images: int, warmup: int = 2) -> dict:
    """Floor, our render call and the rebuilt baseline on the same specs, interleaved per
    image (so a drift in machine load hits all three alike); medians over `images`."""
    import drjit as dr

    from synthgen.core.memory import keep_freed_pages
    from synthgen.render.mitsuba import MitsubaRenderer

    keep_freed_pages()  # as synthgen render's workers (core.memory): floor and ours share the process
    specs = dice_specs(images + warmup, count)
    floor, ours = BareKeptScene(specs), MitsubaRenderer()
    rows: dict[str, list[float]] = {k: [] for k in ("floor", "ours", "update", "rgb", "id", "rebuilt")}
    compiled = {"ours": 0, "rebuilt": 0}
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    for n, spec in enumerate(specs):
        start = time.perf_counter()
        floor.render(spec)
        t_floor = time.perf_counter() - start
        dr.kernel_history()  # drop the floor's kernels
        start = time.perf_counter()
        info = ours.render(spec).info
        t_ours = time.perf_counter() - start
        misses_ours = sum(not k.get("cache_hit", True) for k in dr.kernel_history())
        t_rebuilt = _rebuilt_seconds(ours, spec)
        misses_rebuilt = sum(not k.get("cache_hit", True) for k in dr.kernel_history())
        if n < warmup:
            continue
        compiled["ours"] += misses_ours
        compiled["rebuilt"] += misses_rebuilt
        rows["floor"].append(t_floor)
        rows["ours"].append(t_ours)
        rows["update"].append(info["scene_update_seconds"])
        rows["id"].append(info["id_pass_seconds"])
        rows["rgb"].append(info["render_seconds"] - info["id_pass_seconds"])
        rows["rebuilt"].append(t_rebuilt)
    ours.close()
    out = {k: float(np.median(v)) for k, v in rows.items()}
    out["ratio"] = float(np.sum(rows["ours"]) / np.sum(rows["floor"]))  # compiles of new layouts included
    out["median_ratio"] = out["ours"] / out["floor"]
    out["rebuilt_ratio"] = float(np.sum(rows["rebuilt"]) / np.sum(rows["floor"]))
    out["compiled_per_image"] = {k: v / images for k, v in compiled.items()}
    out["count"], out["images"], out["variant"] = count, images, ours.variant
    return out


def end_to_end(images: int, shard_size: int) -> dict:
    """`synthgen render scenes/dice.yaml` (Mitsuba, one worker) against the floor on the
    same specs: seconds per image, wall clock, startup and writing included."""
    import tempfile
    from dataclasses import replace

    from synthgen.dataset.pipeline import run_render
    from synthgen.render.factory import run_in_fresh_process
    from synthgen.scene.config import load_scene_config

    base = load_scene_config(REPO / "scenes" / "dice.yaml")
    config = replace(base, output=replace(base.output, images=images, shard_size=shard_size, splits=()),
                     render=replace(base.render, renderer="mitsuba"))  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        run_render(config, Path(tmp) / "out", workers=1, progress=False)
        wall = time.perf_counter() - start
        keys = set()
        for shard in (Path(tmp) / "out").rglob("*.tar"):
            with tarfile.open(shard) as tar:
                keys |= {name.split(".")[0] for name in tar.getnames()}
    floor = run_in_fresh_process(_floor_of_config, sorted(keys))
    return {"images": images, "wall_s": wall, "s_per_image": wall / images, "floor": floor,
            "ratio": wall / images / floor}  # fmt: skip


def _floor_of_config(keys: list[str]) -> float:
    """Mean floor seconds per image over the specs of `keys` ("SSSSSS_IIIIII") of scenes/dice.yaml (one warm-up)."""
    from synthgen.scene.config import load_scene_config
    from synthgen.scene.sampler import SceneSampler

    sampler = SceneSampler(load_scene_config(REPO / "scenes" / "dice.yaml"))
    specs = [sampler.sample(int(k[:6]), int(k[7:])) for k in keys]
    times = floor_seconds([specs[0], *specs], warmup=1)
    return float(np.mean(times))


def main() -> None:
    from bench.report import bench_command, machine_description, update_section
    from synthgen.render.factory import run_in_fresh_process

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=12, help="timed images per object count (after 2 warm-ups)")
    parser.add_argument("--e2e-images", type=int, default=24, help="images of the end-to-end synthgen render run")
    parser.add_argument("--out", default=str(REPO / "BENCHMARKS.md"))
    args = parser.parse_args()
    rows = [run_in_fresh_process(compare, (n, n), args.images) for n in (1, 3, 5)]
    for row in rows:
        print(row, flush=True)
    e2e = end_to_end(args.e2e_images, max(1, args.e2e_images // 4))
    print(e2e, flush=True)
    heading = "## Mitsuba against its floor (bench/mitsuba_floor.py)"
    lines = [
        heading,
        "",
        f"Machine: {machine_description()}, no GPU; "
        f"{time.strftime('%Y-%m-%d')}; `{bench_command('bench.mitsuba_floor')}`; variant "
        f"{rows[0]['variant']}. 640x480, scenes/dice.yaml specs (fast preset, 8 spp) with 1, 3 and 5 dice; "
        f"{args.images} timed images per row after 2 warm-ups, the three measurements interleaved per image; "
        "medians (ratios: sums).",
        "",
        "- **floor**: bench/mitsuba_floor.py's bare kept scene (positions, normals, lights through "
        "`mi.traverse`; both passes; read-back). Same meshes, textures, BSDF type, spp.",
        "- **ours**: `MitsubaRenderer.render()`, the whole call: material jitter, checks, ids and depth included.",
        "- **rebuilt**: our backend with the scene built from a dict for each image (what it did before).",
        "",
        "| dice | floor s | ours s | ours / floor, medians | ours / floor, sums | scene update s | RGB pass s "
        "| id pass s | rebuilt s | rebuilt / floor, sums | kernels compiled per image (ours / rebuilt) |",
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    for r in rows:
        c = r["compiled_per_image"]
        lines.append(
            f"| {r['count'][0]} | {r['floor']:.3f} | {r['ours']:.3f} | {r['median_ratio']:.2f}x | {r['ratio']:.2f}x "
            f"| {r['update']:.3f} "
            f"| {r['rgb']:.3f} | {r['id']:.3f} | {r['rebuilt']:.3f} | {r['rebuilt_ratio']:.2f}x "
            f"| {c['ours']:.1f} / {c['rebuilt']:.1f} |"
        )
    lines += [
        "",
        f"End to end, `synthgen render scenes/dice.yaml` (Mitsuba, 1 worker, {e2e['images']} images, 1-5 dice, "
        f"startup, annotation, compositing and shard writing included): {e2e['s_per_image']:.3f} s/image against "
        f"the floor's {e2e['floor']:.3f} s/image on the same specs: **{e2e['ratio']:.2f}x**.",
    ]
    section = "\n".join(lines) + "\n"
    update_section(args.out, heading, section)
    print(section)


if __name__ == "__main__":
    main()
