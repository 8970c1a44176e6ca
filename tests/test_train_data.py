"""train.data.streams: ShardStream over tiny generated shards (no rendering), its tensors and its loader."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from sample_factory import sample_from_masks

from synthgen.dataset.shards import DecodedSample, ShardWriter, read_shard, sample_members
from synthgen.finish.produce import Sample
from train.data.batch import TensorSample, collate_samples
from train.data.streams import ShardStream, StreamOptions, make_loader

H, W = 12, 16
K = np.array([[20.0, 0.0, 7.5], [0.0, 20.0, 5.5], [0.0, 0.0, 1.0]])
SHARDS, PER_SHARD = 3, 4


def make_sample(seed: int, n_objects: int) -> Sample:
    """`n_objects` boxes on a noise image, later instances drawn over earlier ones."""
    rng = np.random.default_rng(seed)
    ids = np.zeros((H, W), np.uint16)
    fulls = []
    for i in range(n_objects):
        full = np.zeros((H, W), bool)
        y, x = rng.integers(0, H // 2), rng.integers(0, W // 2)
        full[y : y + 5, x : x + 7] = True
        ids[full] = i + 1
        fulls.append(full)
    depth = np.where(ids > 0, 0.8, 0.0).astype(np.float32)
    classes = [(f"obj{c}", int(c)) for c in rng.integers(1, 5, n_objects)]
    return sample_from_masks(rng, fulls, classes, ids, depth, K, seed, render_info={"renderer": "test"})


def write_dataset(folder: Path, objects_of=lambda i: 1 + i % 3) -> list[Path]:
    """SHARDS shards of PER_SHARD samples (PNG images, exact) and a minimal dataset.json."""
    folder.mkdir(parents=True, exist_ok=True)
    paths, manifest = [], {"shards": {}, "config": None}
    for s in range(SHARDS):
        path = folder / f"shard-{s:06d}.tar"
        keys = [f"{s:06d}_{j:06d}" for j in range(PER_SHARD)]
        with ShardWriter(path) as writer:
            for j, key in enumerate(keys):
                i = s * PER_SHARD + j
                writer.add(key, sample_members(key, make_sample(i, objects_of(i)), image_format="png"))
        manifest["shards"][path.name] = {"split": "", "shard_index": s, "keys": keys}
        paths.append(path)
    (folder / "dataset.json").write_text(json.dumps(manifest))
    return paths


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> tuple[Path, list[Path]]:
    folder = tmp_path_factory.mktemp("dataset")
    return folder, write_dataset(folder)


@pytest.fixture(scope="module")
def decoded(dataset) -> dict[str, DecodedSample]:
    return {d.key: d for path in dataset[1] for d in read_shard(path)}


def all_keys() -> list[str]:
    return [f"{s:06d}_{j:06d}" for s in range(SHARDS) for j in range(PER_SHARD)]


def loader_keys(loader) -> list[str]:
    return [key for batch in loader for key in batch.key]


# ----------------------------------------------------------------------------- epochs and splitting


@pytest.mark.parametrize("num_workers", [0, 1, 2])
def test_every_sample_is_seen_exactly_once_per_epoch(dataset, num_workers):
    loader = make_loader(dataset[0], batch_size=3, num_workers=num_workers, shuffle_buffer=3,
                         options=StreamOptions(seed=5))  # fmt: skip
    for epoch in range(2):
        loader.dataset.set_epoch(epoch)
        keys = loader_keys(loader)
        assert sorted(keys) == all_keys(), f"epoch {epoch}"


def test_ranks_and_workers_together_see_every_sample_once(dataset):
    keys = []
    for rank in range(2):
        stream = ShardStream(dataset[0], options=StreamOptions(rank=rank, world_size=2, seed=1))
        keys += loader_keys(
            torch.utils.data.DataLoader(stream, batch_size=2, num_workers=2, collate_fn=collate_samples)
        )
    assert sorted(keys) == all_keys()


def test_same_seed_and_epoch_give_the_same_order_and_another_epoch_a_different_one(dataset):
    def order(seed, epoch):
        return [s.key for s in ShardStream(dataset[0], shuffle_buffer=4, options=StreamOptions(seed=seed, epoch=epoch))]

    assert order(3, 0) == order(3, 0)
    assert order(3, 0) != order(3, 1)
    assert sorted(order(3, 1)) == all_keys()


def test_set_epoch_reaches_persistent_workers(dataset):
    loader = make_loader(dataset[0], batch_size=4, num_workers=2, shuffle_buffer=4, options=StreamOptions(seed=3))
    first = loader_keys(loader)
    loader.dataset.set_epoch(1)
    second = loader_keys(loader)
    loader.dataset.set_epoch(0)
    assert loader_keys(loader) == first != second
    assert sorted(second) == all_keys()


def test_without_shuffling_samples_come_in_file_order(dataset):
    assert [s.key for s in ShardStream(dataset[1], shuffle_shards=False)] == all_keys()


def test_split_of_a_list_source_is_an_error(dataset):
    with pytest.raises(ValueError, match="dataset folder"):
        ShardStream(dataset[1], split="train")


# ----------------------------------------------------------------------------- tensors


def test_tensors_have_the_documented_shapes_and_dtypes(dataset):
    options = StreamOptions(max_objects=5, decode_masks=True)
    batch = next(iter(make_loader(dataset[0], batch_size=2, num_workers=0, options=options)))
    expected = {
        "image": ((2, 3, H, W), torch.float32),
        "K": ((2, 3, 3), torch.float32),
        "obj_ids": ((2, 5), torch.int64),
        "R": ((2, 5, 3, 3), torch.float32),
        "t": ((2, 5, 3), torch.float32),
        "visib_fract": ((2, 5), torch.float32),
        "bbox_visib": ((2, 5, 4), torch.float32),
        "valid": ((2, 5), torch.bool),
        "masks": ((2, 5, H, W), torch.bool),
        "masks_visib": ((2, 5, H, W), torch.bool),
    }
    present = {f.name for f in dataclasses.fields(batch) if isinstance(getattr(batch, f.name), torch.Tensor)}
    assert present == set(expected) and batch.K_source is None and dict(batch.extras) == {}
    assert isinstance(batch.key, list) and len(batch.key) == 2
    for name, (shape, dtype) in expected.items():
        assert (tuple(getattr(batch, name).shape), getattr(batch, name).dtype) == (shape, dtype), name


def test_values_equal_the_decoded_sample_and_padding_is_flagged(dataset, decoded):
    for sample in ShardStream(dataset[0], options=StreamOptions(max_objects=4, decode_masks=True)):
        d = decoded[sample.key]
        n = len(d.obj_ids)
        np.testing.assert_array_equal(sample.image.numpy(), d.image.transpose(2, 0, 1) / np.float32(255))
        assert 0.0 <= sample.image.min() and sample.image.max() <= 1.0
        np.testing.assert_allclose(sample.K.numpy(), d.K, rtol=0, atol=1e-6)
        assert sample.valid.tolist() == [True] * n + [False] * (4 - n)
        assert sample.obj_ids.tolist() == d.obj_ids + [0] * (4 - n)
        for i, (R, t) in enumerate(d.poses):
            np.testing.assert_allclose(sample.R[i].numpy(), R, rtol=0, atol=1e-6)
            np.testing.assert_allclose(sample.t[i].numpy(), t, rtol=0, atol=1e-6)
        assert torch.equal(sample.R[n:], torch.eye(3).expand(4 - n, 3, 3))
        assert not sample.t[n:].any()
        np.testing.assert_allclose(sample.visib_fract[:n].numpy(), [g["visib_fract"] for g in d.gt_info])
        np.testing.assert_array_equal(sample.bbox_visib[:n].numpy(), [g["bbox_visib"] for g in d.gt_info])
        assert not sample.visib_fract[n:].any() and (sample.bbox_visib[n:] == -1).all()
        np.testing.assert_array_equal(sample.masks_visib[:n].numpy(), d.masks_visib)
        np.testing.assert_array_equal(sample.masks[:n].numpy(), d.masks)
        assert not sample.masks[n:].any()


def test_a_sample_with_more_objects_than_max_objects_is_an_error_naming_it(dataset):
    with pytest.raises(ValueError, match=r"shard-000000\.tar:000000_000002: 3 objects but max_objects=2"):
        list(ShardStream(dataset[0], shuffle_shards=False, options=StreamOptions(max_objects=2)))


def test_collating_different_image_sizes_names_the_samples(dataset):
    a, b = list(ShardStream(dataset[1], shuffle_shards=False))[:2]
    b = dataclasses.replace(b, image=b.image[:, :-1])
    with pytest.raises(ValueError, match="000000_000001"):
        collate_samples([a, b])


# ----------------------------------------------------------------------------- webdataset route


def test_webdataset_urls_yield_the_same_samples_as_local_files(dataset):
    local = list(ShardStream(dataset[1], shuffle_shards=False))
    urls = [f"file:{p}" for p in dataset[1]]
    remote = list(ShardStream(urls, shuffle_shards=False))
    assert [s.key for s in remote] == [s.key for s in local] == all_keys()
    for a, b in zip(local, remote, strict=True):
        for field in dataclasses.fields(TensorSample):
            x, y = getattr(a, field.name), getattr(b, field.name)
            assert torch.equal(x, y) if isinstance(x, torch.Tensor) else x == y, field.name


def test_a_brace_pattern_with_workers_sees_every_sample_once(dataset):
    folder = dataset[0]
    pattern = f"file:{folder}/shard-{{000000..{SHARDS - 1:06d}}}.tar"
    assert sorted(loader_keys(make_loader(pattern, batch_size=5, num_workers=2))) == all_keys()


def test_make_loader_resizes_to_the_input_size_and_keeps_the_stored_K(dataset, decoded):
    loader = make_loader(dataset[1], batch_size=2, num_workers=1, shuffle_shards=False, input_size=32)
    batch = next(iter(loader))
    assert tuple(batch.image.shape) == (2, 3, 32, 32)
    d = decoded[batch.key[0]]
    np.testing.assert_allclose(batch.K_source[0].numpy(), d.K, rtol=0, atol=1e-6)
    assert batch.K[0, 0, 0].item() == pytest.approx(d.K[0][0] * 32 / W, rel=1e-6)
    augmented = next(iter(make_loader(dataset[1], batch_size=2, num_workers=0, input_size=32, augment=True)))
    assert tuple(augmented.image.shape) == (2, 3, 32, 32)
    with pytest.raises(ValueError, match="needs input_size"):
        make_loader(dataset[0], batch_size=2, num_workers=0, augment=True)
