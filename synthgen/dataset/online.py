"""Online generation: samples drawn, rendered and encoded on demand, on the shard writer's own path.

The trainer's `--online SCENE.yaml` (train.data.streams.OnlineStream) reads no dataset: each DataLoader
worker owns one synthgen.dataset.sample_maker.SampleMaker (a SceneSampler and one renderer, built
in the worker, kept for every later epoch) and makes sample `index` of virtual shard `shard` with
it, as every `synthgen render` shard task does. So an online sample is what a render of the same
scene, seed and key writes (annotations, masks, camera and depth byte for byte; the render itself
repeats to float rounding only, so the image may differ by a level and the metered exposure in
the last digits), and decodes (synthgen.dataset.shards.decode_sample) to what the shard reader
yields. The workers' renderers take Mitsuba's variant verdicts from the trainer
(`settle_renderer_probes`, before they are spawned) instead of probing again.

Keys (docs/architecture.md, "Online generation"): an epoch of E images is cut into
S = ceil(E / shard_size) virtual shards; image n of epoch e is sample j = n % shard_size of
virtual shard v = first_shard + e * S + n // shard_size (`online_seed_path`), key "v_j" as in a
render. `first_shard` defaults to ONLINE_FIRST_SHARD (1,000,000), far above the shards 0..N-1 of
any dataset rendered from the same scene and seed, so online samples never repeat one of those,
and no two epochs share a key.

`--cache DIR` (`OnlineCache`): every worker also appends what it rendered to DIR as complete
shards of shard_size samples, numbered in the order they are finished (not by virtual shard).
A shard is written under a temporary name; then, under the folder's lock (synthgen.core.folder_lock,
waited for), it takes the next number n, is renamed to shard-{n:06d}.tar, and dataset.json is
rewritten: the scene's config with output.images = (n + 1) * shard_size and no splits (so it plans
exactly the shards listed and `synthgen check DIR` passes), state "complete", and "online" recording the
first_shard, seed, scene file and renderer. A worker's partial shard is dropped when it stops
(those samples were trained on but are not cached). A key already in the cache (e.g. rendered
ahead of a checkpoint, then again after the resume) is not written twice.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import secrets
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from synthgen.core.files import TEMP_GLOB, fsync_dir
from synthgen.core.folder_lock import FolderLock
from synthgen.core.processes import pid_alive
from synthgen.dataset.manifest import (
    manifest_path,
    read_manifest,
    scene_manifest,
    shard_name,
    shard_record,
    write_key_to_shard,
    write_manifest,
)
from synthgen.render.mitsuba_variants import VariantVerdicts
from synthgen.scene.config import SceneConfig, config_hash

# SceneConfig, VariantVerdicts and config_hash are here for the trainer, which imports synthgen.dataset only.
__all__ = [
    "ONLINE_FIRST_SHARD",
    "OnlineCache",
    "SceneConfig",
    "VariantVerdicts",
    "config_hash",
    "load_online_config",
    "online_seed_path",
    "prepare_cache",
    "settle_renderer_probes",
    "spec_instances",
    "write_models",
]

ONLINE_FIRST_SHARD = 1_000_000
_PENDING_PREFIX = ".online-"  # a finished cache shard waiting for its number: .online-PID-TOKEN.tar
_PID_RE = re.compile(r"(?:\.tmp-|^\.online-)(\d+)-")


def settle_renderer_probes(renderer: str) -> VariantVerdicts | None:
    """Before online workers are spawned: probe Mitsuba's JIT variants once, in this process.

    Returns:
        The verdicts, for each worker's SampleMaker (synthgen.dataset.sample_maker), so that
        its renderer starts without probing again; None for Blender (nothing to probe).
    """
    if renderer != "mitsuba":
        return None
    from synthgen.render.mitsuba_variants import settle_variant_probes, start_variant_probes

    start_variant_probes()
    return settle_variant_probes()


def load_online_config(scene: str | Path | SceneConfig, renderer: str | None = "mitsuba") -> SceneConfig:
    """The SceneConfig online samples are drawn from: a scene YAML (or a config) with `renderer` set.

    Args:
        scene: a scene file (synthgen.scene.config.load_scene_config) or an already loaded config.
        renderer: "mitsuba" or "blender" (render.renderer override); None keeps the scene's.

    Raises:
        FileNotFoundError, ValueError: the scene file is missing or invalid, or the renderer is
            unknown; the message names the file and the field.
    """
    from synthgen.scene.config import load_scene_config
    from synthgen.scene.overrides import with_overrides

    config = scene if isinstance(scene, SceneConfig) else load_scene_config(scene)
    return with_overrides(config, renderer=renderer)


def online_seed_path(first_shard: int, epoch: int, n: int, epoch_images: int, shard_size: int) -> tuple[int, int]:
    """(virtual shard, index) of image n of `epoch` (module docstring): the seed path and key of the sample."""
    per_epoch = math.ceil(epoch_images / shard_size)
    return first_shard + epoch * per_epoch + n // shard_size, n % shard_size


def spec_instances(
    config: SceneConfig, seed_paths: Iterable[tuple[int, int]]
) -> tuple[list[tuple[int, np.ndarray, np.ndarray]], list[np.ndarray]]:
    """The annotated poses and cameras of samples, from their SceneSpecs alone (nothing is rendered).

    Each spec's geometric augmentation (shift, in-plane rotation) is applied to its K and poses
    with synthgen.scene.sampler.augmented_camera_and_poses, the computation produce_sample's warp
    uses, so these are the K and (R, t) the samples' camera.json and gt.json will hold.

    Returns:
        ([(obj_id, R (3, 3), t (3,) metres) per instance], [K (3, 3) per sample]).
    """
    from synthgen.scene.sampler import SceneSampler, augmented_camera_and_poses

    sampler = SceneSampler(config)
    instances: list[tuple[int, np.ndarray, np.ndarray]] = []
    cameras: list[np.ndarray] = []
    for shard, index in seed_paths:
        spec = sampler.sample(shard, index)
        K0 = np.asarray(spec.camera.K, np.float64).reshape(3, 3)
        poses = [(np.asarray(o.R, np.float64).reshape(3, 3), np.asarray(o.t, np.float64)) for o in spec.objects]
        K, poses = augmented_camera_and_poses(K0, poses, spec.augmentation)
        cameras.append(K)
        instances += [(int(o.class_id), R, t) for o, (R, t) in zip(spec.objects, poses, strict=True)]
    return instances, cameras


def write_models(folder: str | Path, config: SceneConfig) -> Path:
    """FOLDER/models, the scene's BOP models folder (bop_io.write_models_folder), written once; returns it."""
    from synthgen.assets.registry import load_registry
    from synthgen.dataset.bop_io import write_models_folder

    folder = Path(folder)
    if not (folder / "models" / "models_info.json").exists():
        folder.mkdir(parents=True, exist_ok=True)
        write_models_folder(folder, load_registry(config.objects.asset_dirs), list(config.objects.classes))
    return folder / "models"


# ----------------------------------------------------------------------------- the cache


def _cache_config(config: SceneConfig, shards: int) -> SceneConfig:
    """The config a cache of `shards` shards records: plan_shards of it plans exactly those shards."""
    output = dataclasses.replace(config.output, images=shards * config.output.shard_size, splits=())
    return dataclasses.replace(config, output=output)


def _check_cache_manifest(folder: Path, manifest: dict[str, Any], config: SceneConfig, first_shard: int) -> None:
    """Refuse a folder holding anything but an online cache of this scene, seed and first shard."""
    where = manifest_path(folder)
    online = manifest.get("online")
    if not isinstance(online, dict):
        raise ValueError(
            f"{where}: --cache {folder} holds a dataset that is not an online cache (no 'online' record); "
            "give an empty or new folder"
        )
    shards = len(manifest.get("shards", {}))
    mine = config_hash(_cache_config(config, shards))
    if manifest.get("config_hash") != mine or online.get("first_shard") != first_shard:
        raise ValueError(
            f"{where}: --cache {folder} holds the online cache of another scene config, seed or first shard "
            f"(config_hash {str(manifest.get('config_hash'))[:12]} vs {mine[:12]}, first_shard "
            f"{online.get('first_shard')} vs {first_shard}); give a new --cache folder"
        )


def prepare_cache(folder: str | Path, config: SceneConfig, first_shard: int) -> Path:
    """Make FOLDER ready for `OnlineCache` writers before any of them starts; returns FOLDER/models.

    Under the folder's lock: refuses a folder that holds another dataset or another scene's
    cache, removes the temporary files of processes that no longer run (a killed worker's
    partial shard), and writes the BOP models folder once.

    Raises:
        ValueError: the folder holds a dataset other than an online cache of this config and
            first_shard; the message names dataset.json and says to give a new folder.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with FolderLock(folder, wait=True):
        if manifest_path(folder).exists():
            _check_cache_manifest(folder, read_manifest(folder), config, first_shard)
        stale = [*folder.glob(TEMP_GLOB), *folder.glob(f"{_PENDING_PREFIX}*.tar")]
        for path in stale:
            match = _PID_RE.search(path.name)
            if match and not pid_alive(int(match.group(1))) and path.exists():
                path.unlink()
        return write_models(folder, config)


class OnlineCache:
    """One process's appender of complete shards to an online cache folder (module docstring).

    Args:
        folder: the cache folder, already made ready by `prepare_cache`.
        config: the scene config the samples are drawn from (with its renderer).
        first_shard: the stream's first virtual shard, recorded in dataset.json "online".
    """

    def __init__(self, folder: str | Path, config: SceneConfig, first_shard: int):
        self.folder = Path(folder)
        self.config = config
        self.first_shard = int(first_shard)
        self.shard_size = config.output.shard_size
        self._writer: Any = None
        self._keys: list[str] = []
        with FolderLock(self.folder, wait=True):
            self.known = self._cached_keys()

    def _cached_keys(self) -> set[str]:
        if not manifest_path(self.folder).exists():
            return set()
        manifest = read_manifest(self.folder)
        return {k for record in manifest.get("shards", {}).values() for k in record.get("keys", [])}

    def add(self, key: str, members: dict[str, bytes]) -> None:
        """Append one sample (its tar members); a full shard is numbered and listed at once."""
        from synthgen.dataset.shards import ShardWriter

        if key in self.known:
            return
        if self._writer is None:
            name = f"{_PENDING_PREFIX}{os.getpid()}-{secrets.token_hex(4)}.tar"
            self._writer, self._keys = ShardWriter(self.folder / name), []
        self._writer.add(key, members)
        self._keys.append(key)
        self.known.add(key)
        if self._writer.samples >= self.shard_size:
            self._commit()

    def _commit(self) -> None:
        from synthgen.dataset.shards import ShardWriter, iter_shard

        writer, keys, self._writer = self._writer, self._keys, None
        record = writer.close()
        pending = writer.final_path
        with FolderLock(self.folder, wait=True):
            manifest = read_manifest(self.folder) if manifest_path(self.folder).exists() else None
            cached = self._cached_keys()
            self.known |= cached
            if cached & set(keys):  # another writer cached some of these keys meanwhile: keep one copy
                keys = [k for k in keys if k not in cached]
                if not keys:
                    pending.unlink()
                    return
                with ShardWriter(pending) as again:
                    for key, fields in iter_shard(pending):
                        if key in keys:
                            again.add(key, {f"{key}.{ext}": data for ext, data in fields.items()})
                record = again.record
            shards = {} if manifest is None else dict(manifest["shards"])
            n = len(shards)
            final = self.folder / shard_name(n)
            os.replace(pending, final)
            fsync_dir(self.folder)
            shards[final.name] = shard_record(dataclasses.replace(record, name=final.name), n, "", keys)
            config = _cache_config(self.config, n + 1)
            online = {
                "first_shard": self.first_shard,
                "seed": config.seed,
                "scene": config.source,
                "renderer": config.render.renderer,
            }
            manifest = scene_manifest(config, shards, "complete", online=online)
            write_key_to_shard(self.folder, "", shards)
            write_manifest(self.folder, manifest)

    def close(self) -> None:
        """Drop the partial shard, if any (idempotent): only complete shards are cached."""
        writer, self._writer = self._writer, None
        if writer is not None:
            writer.abort()
