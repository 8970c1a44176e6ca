"""Bare kept-scene Mitsuba: the floor our Mitsuba backend is measured against.

    .venv/bin/python bench/mitsuba_floor.py [--images 12] [--count 1 5]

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

bench/render.py and bench/online.py import `floor_seconds` to measure the floor in the
same run as the backend.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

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
        out.add_attribute("vertex_color", 3, mi.Float(linear.astype(np.float32).ravel()))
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
    """Seconds per image (update + both renders + read-back) for `specs[warmup:]`."""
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=12, help="timed images (after one warm-up)")
    parser.add_argument("--count", type=int, nargs=2, default=[1, 5], metavar=("MIN", "MAX"))
    parser.add_argument("--variant", default="llvm_ad_rgb")
    args = parser.parse_args()
    times = floor_seconds(dice_specs(args.images + 1, tuple(args.count)), args.variant)
    print(f"floor ({args.variant}, {args.count[0]}-{args.count[1]} dice): {np.mean(times):.3f} s/img "
          f"(min {min(times):.3f}, max {max(times):.3f})")  # fmt: skip


if __name__ == "__main__":
    main()
