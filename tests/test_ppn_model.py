"""train.backbones.darknet and train.ppn.network: the Darknet-19 encoder, Darknet .weights I/O and the PPN's
shapes, init and weight loading."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from train.backbones.darknet import (
    ConvBNLeaky,
    Darknet19Encoder,
    darknet_reorg,
    load_darknet_weights,
    save_darknet_weights,
)
from train.ppn.network import PPN, PPN_CONFIGS, PPNConfig, count_parameters, ppn_config

HEADER_BYTES = 20  # int32 major, minor, revision + int64 seen


def n_convs(module: nn.Module) -> int:
    return sum(isinstance(m, nn.Conv2d) for m in module.modules())


def randomise(encoder: Darknet19Encoder, seed: int) -> Darknet19Encoder:
    """Give every parameter and BN buffer distinct random values (running_var > 0, as in a trained file)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for layer in encoder.conv_layers():
            for t in (layer.conv.weight, layer.bn.weight, layer.bn.bias, layer.bn.running_mean):
                t.copy_(torch.randn(t.shape, generator=gen) * 0.1)
            layer.bn.running_var.copy_(torch.rand(layer.bn.running_var.shape, generator=gen) + 0.5)
    return encoder


def encoder_tensors(encoder: Darknet19Encoder) -> list[torch.Tensor]:
    return [
        t.detach().clone()
        for layer in encoder.conv_layers()
        for t in (layer.bn.bias, layer.bn.weight, layer.bn.running_mean, layer.bn.running_var, layer.conv.weight)
    ]


def layer_bytes(layer: ConvBNLeaky) -> int:
    return 4 * (4 * layer.bn.num_features + layer.conv.weight.numel())


@pytest.fixture(scope="module")
def full_ppn() -> PPN:
    torch.manual_seed(0)
    return PPN(PPN_CONFIGS["full"]).eval()


def test_full_config_has_yolov2_encoder_and_paper_grid(full_ppn):
    config = full_ppn.config
    assert (config.grid, config.embed_dim) == (13, 1024)
    assert len(full_ppn.encoder.conv_layers()) == 22
    assert n_convs(full_ppn.encoder) == 22
    assert sum(isinstance(m, nn.MaxPool2d) for m in full_ppn.encoder.modules()) == 5
    assert full_ppn.encoder.head.conv.in_channels == 256 + 1024  # reorganised passthrough + main branch


def test_full_forward_gives_documented_shapes(full_ppn):
    with torch.no_grad():
        out = full_ppn(torch.rand(1, 3, 416, 416))
    assert {k: tuple(v.shape) for k, v in out.items()} == {
        "quat": (1, 1, 4, 13, 13),
        "offset": (1, 1, 2, 13, 13),
        "depth": (1, 1, 13, 13),
        "conf": (1, 1, 13, 13),
    }


@pytest.mark.parametrize("num_classes", [1, 3])
def test_tiny_forward_gives_per_class_outputs_on_10x10_grid(num_classes):
    model = PPN(ppn_config("tiny", num_classes)).eval()
    with torch.no_grad():
        out = model(torch.rand(2, 3, 320, 320))
    c = num_classes
    assert tuple(out["quat"].shape) == (2, c, 4, 10, 10)
    assert tuple(out["offset"].shape) == (2, c, 2, 10, 10)
    assert tuple(out["depth"].shape) == (2, c, 10, 10)
    assert tuple(out["conf"].shape) == (2, c, 10, 10)


def test_decoders_have_8_8_7_conv_layers_ending_in_plain_1x1_conv():
    model = PPN(ppn_config("tiny", 2))
    assert (n_convs(model.rotation), n_convs(model.translation), n_convs(model.confidence)) == (8, 8, 7)
    for decoder, out_ch in ((model.rotation, 8), (model.translation, 6), (model.confidence, 2)):
        final = decoder[-1]
        assert isinstance(final, nn.Conv2d) and final.kernel_size == (1, 1) and final.bias is not None
        assert final.out_channels == out_ch


def test_init_gives_low_confidence_and_identity_quaternion():
    torch.manual_seed(0)
    model = PPN(ppn_config("tiny", 2)).eval()
    with torch.no_grad():
        out = model(torch.rand(2, 3, 320, 320))
    assert torch.sigmoid(out["conf"]).max() < 0.05
    identity = torch.tensor([1.0, 0.0, 0.0, 0.0]).view(1, 1, 4, 1, 1)
    assert (out["quat"] - identity).abs().max() < 0.1


def test_darknet_reorg_matches_darknet_reorg_cpu_loop():
    # A literal port of pjreddie/darknet src/blas.c reorg_cpu(x, w, h, c, batch, stride, forward=0, out).
    b, c, h, w, s = 2, 8, 4, 6, 2
    x = torch.arange(b * c * h * w, dtype=torch.float32).view(b, c, h, w)
    flat_x, flat_out = x.flatten(), torch.empty(b * c * h * w)
    out_c = c // (s * s)
    for bi in range(b):
        for k in range(c):
            for j in range(h):
                for i in range(w):
                    in_index = i + w * (j + h * (k + c * bi))
                    c2, offset = k % out_c, k // out_c
                    w2, h2 = i * s + offset % s, j * s + offset // s
                    flat_out[in_index] = flat_x[w2 + w * s * (h2 + h * s * (c2 + out_c * bi))]
    expected = flat_out.view(b, c * s * s, h // s, w // s)
    assert torch.equal(darknet_reorg(x, s), expected)


def test_darknet_weights_round_trip_reproduces_parameters_and_outputs(tmp_path):
    source = randomise(Darknet19Encoder(width=0.25, embed_dim=64), seed=1).eval()
    path = tmp_path / "tiny.weights"
    save_darknet_weights(source, path, seen=12345)
    target = Darknet19Encoder(width=0.25, embed_dim=64).eval()
    assert load_darknet_weights(target, path) == 22
    for a, b in zip(encoder_tensors(source), encoder_tensors(target), strict=True):
        assert torch.equal(a, b)
    x = torch.rand(2, 3, 64, 96)
    with torch.no_grad():
        assert torch.equal(source(x), target(x))
    header = np.fromfile(path, "<i4", count=3)
    assert header.tolist() == [0, 2, 0] and np.fromfile(path, "<i8", count=1, offset=12)[0] == 12345


def test_darknet_weights_with_int32_seen_header_and_trailing_layers_load(tmp_path):
    # Version 0.1 headers store `seen` as int32; yolov2.weights-like files carry a detection conv after ours.
    source = randomise(Darknet19Encoder(width=0.25, embed_dim=64), seed=2)
    full = tmp_path / "full.weights"
    save_darknet_weights(source, full)
    old = tmp_path / "old.weights"
    body = full.read_bytes()[HEADER_BYTES:]
    extra = np.random.default_rng(0).standard_normal(1000).astype("<f4").tobytes()
    old.write_bytes(np.array([0, 1, 0, 7], "<i4").tobytes() + body + extra)
    target = Darknet19Encoder(width=0.25, embed_dim=64)
    assert load_darknet_weights(target, old) == 22
    for a, b in zip(encoder_tensors(source), encoder_tensors(target), strict=True):
        assert torch.equal(a, b)


def test_truncated_darknet_file_loads_whole_layers_and_leaves_the_rest(tmp_path):
    source = randomise(Darknet19Encoder(width=0.25, embed_dim=64), seed=3)
    full = tmp_path / "full.weights"
    save_darknet_weights(source, full)
    layers = source.conv_layers()
    cut = tmp_path / "two_layers.weights"
    cut.write_bytes(full.read_bytes()[: HEADER_BYTES + layer_bytes(layers[0]) + layer_bytes(layers[1])])
    target = Darknet19Encoder(width=0.25, embed_dim=64)
    before = encoder_tensors(target)
    assert load_darknet_weights(target, cut) == 2
    after, expected = encoder_tensors(target), encoder_tensors(source)
    assert all(torch.equal(a, b) for a, b in zip(after[:10], expected[:10], strict=True))  # 5 tensors per layer
    assert all(torch.equal(a, b) for a, b in zip(after[10:], before[10:], strict=True))


def test_darknet_file_cut_inside_a_layer_raises_naming_file_and_layer(tmp_path):
    source = Darknet19Encoder(width=0.25, embed_dim=64)
    full = tmp_path / "full.weights"
    save_darknet_weights(source, full)
    layers = source.conv_layers()
    cut = tmp_path / "cut.weights"
    cut.write_bytes(full.read_bytes()[: HEADER_BYTES + layer_bytes(layers[0]) + layer_bytes(layers[1]) // 2])
    target = Darknet19Encoder(width=0.25, embed_dim=64)
    before = encoder_tensors(target)
    with pytest.raises(ValueError, match="conv layer 2 of 22") as err:
        load_darknet_weights(target, cut)
    assert str(cut) in str(err.value)
    assert all(torch.equal(a, b) for a, b in zip(encoder_tensors(target), before, strict=True))  # nothing loaded


@pytest.mark.parametrize(("file_width", "encoder_width"), [(0.25, 0.5), (0.5, 0.25)])
def test_darknet_file_of_another_width_raises_naming_file(tmp_path, file_width, encoder_width):
    path = tmp_path / f"width{file_width}.weights"
    save_darknet_weights(Darknet19Encoder(width=file_width, embed_dim=64), path)
    with pytest.raises(ValueError, match="width") as err:
        load_darknet_weights(Darknet19Encoder(width=encoder_width, embed_dim=64), path)
    assert str(path) in str(err.value)


def test_darknet_file_shorter_than_header_raises(tmp_path):
    path = tmp_path / "stub.weights"
    path.write_bytes(b"\0" * 8)
    with pytest.raises(ValueError, match=r"shorter than a Darknet \.weights header") as err:
        load_darknet_weights(Darknet19Encoder(width=0.25, embed_dim=64), path)
    assert str(path) in str(err.value)


def test_encoder_rejects_sizes_not_multiple_of_32():
    with pytest.raises(ValueError, match=r"multiples of 32.*\(1, 3, 64, 80\)"):
        Darknet19Encoder(width=0.25, embed_dim=64)(torch.rand(1, 3, 64, 80))


def test_ppn_rejects_wrong_input_size_quoting_expected_size():
    model = PPN(ppn_config("tiny", 1))
    with pytest.raises(ValueError, match=r"\(B, 3, 320, 320\), got shape \(1, 3, 416, 416\)"):
        model(torch.rand(1, 3, 416, 416))


@pytest.mark.parametrize("wrapped", [False, True])
def test_ppn_load_weights_round_trips_a_state_dict(tmp_path, wrapped):
    torch.manual_seed(4)
    source = PPN(ppn_config("tiny", 2))
    path = tmp_path / "ppn.pt"
    torch.save({"model": source.state_dict(), "epoch": 3} if wrapped else source.state_dict(), path)
    target = PPN(ppn_config("tiny", 2))
    message = target.load_weights(path)
    assert str(path) in message
    for key, value in source.state_dict().items():
        assert torch.equal(value, target.state_dict()[key]), key


def test_ppn_load_weights_of_other_config_raises_mentioning_config(tmp_path):
    path = tmp_path / "ppn3.pt"
    torch.save(PPN(ppn_config("tiny", 3)).state_dict(), path)
    with pytest.raises(ValueError, match="--config") as err:
        PPN(ppn_config("tiny", 1)).load_weights(path)
    assert str(path) in str(err.value) and "rotation." in str(err.value)


def test_ppn_load_weights_of_a_non_checkpoint_raises_naming_file(tmp_path):
    path = tmp_path / "notes.pt"
    path.write_bytes(b"not a checkpoint " * 10)
    with pytest.raises(ValueError, match="not a PyTorch weight file") as err:
        PPN(ppn_config("tiny", 1)).load_weights(path)
    assert str(path) in str(err.value)


def test_ppn_load_weights_sends_darknet_files_to_the_encoder(tmp_path):
    source = randomise(Darknet19Encoder(width=0.25, embed_dim=256), seed=5)
    path = tmp_path / "tiny.weights"
    save_darknet_weights(source, path)
    model = PPN(ppn_config("tiny", 1))
    assert model.load_weights(path) == f"loaded 22 Darknet conv layers into the encoder from {path}"
    assert torch.equal(model.encoder.head.conv.weight, source.head.conv.weight)


def test_ppn_config_validates_and_names_known_configs():
    with pytest.raises(ValueError, match=r"\['full', 'tiny'\]"):
        ppn_config("huge", 1)
    with pytest.raises(ValueError, match="multiple of 32"):
        PPNConfig("odd", 400, 1.0, 1024, 1.0)
    with pytest.raises(ValueError, match="num_classes"):
        ppn_config("tiny", 0)
    assert ppn_config("full", 4).num_classes == 4 and PPN_CONFIGS["full"].num_classes == 1


def test_tiny_model_has_under_a_tenth_of_the_full_parameters(full_ppn):
    assert count_parameters(PPN(ppn_config("tiny", 1))) < count_parameters(full_ppn) / 10
