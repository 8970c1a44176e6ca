"""train.marn.network and its parts: ResNet-18, FlowNetS, the warp, the attention and the orthogonality loss."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from train.backbones.flownet import FlowNetS, load_flownets_weights
from train.backbones.resnet import ResNet18, load_resnet18_weights
from train.marn.network import MARN, MARNConfig, marn_config, orthogonality_loss, warp_by_flow
from train.ppn.network import count_parameters

BATCH = 2
TINY_CROP = 64
# torchvision's resnet18(): 11,689,512 parameters, of which fc (512 x 1000 + 1000) holds 513,000.
TORCHVISION_RESNET18_PARAMETERS = 11_689_512
RESNET18_FC_PARAMETERS = 513_000
# MARN "full" (v4): ResNet-18 encoder 11,176,512 + decoder + FlowNetS 38,675,536 + attention + head
# (its hidden FC, 8 * 32 * 32 -> 256, holds 2,097,408): 54,916,399 in all. "tiny" (v4): 1,710,327.
FULL_MARN_PARAMETERS = 54_916_399
TINY_MARN_PARAMETERS = 1_710_327


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Run on one thread: for these tiny tensors the intra-op thread barriers cost more than they save."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def crops(seed: int = 0, size: int = TINY_CROP) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(BATCH, 3, size, size, generator=gen), torch.rand(BATCH, 3, size, size, generator=gen)


def tiny_marn(variant: str = "v4", seed: int = 0) -> MARN:
    torch.manual_seed(seed)
    return MARN(marn_config("tiny", variant))


def training_loss(out: dict) -> torch.Tensor:
    """A loss on both outputs (and the attention's regulariser): targets away from the init, so nothing is 0."""
    gen = torch.Generator().manual_seed(1)
    loss = (out["delta_quat"] - torch.randn(out["delta_quat"].shape, generator=gen)).pow(2).sum()
    loss = loss + (out["delta_t"] - torch.randn(out["delta_t"].shape, generator=gen)).pow(2).sum()
    if out["attention"] is not None:
        loss = loss + orthogonality_loss(out["attention"])
    return loss


def randomise(model: nn.Module, seed: int) -> nn.Module:
    """Distinct random values in every parameter and buffer (running_var > 0), so a load is visible."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, tensor in model.state_dict().items():
            if tensor.is_floating_point():
                values = torch.rand(tensor.shape, generator=gen) + 0.5 if name.endswith("running_var") else None
                tensor.copy_(values if values is not None else torch.randn(tensor.shape, generator=gen) * 0.1)
    return model


# --- MARN -----------------------------------------------------------------------------------


def test_every_v4_parameter_gets_a_finite_nonzero_gradient():
    model = tiny_marn("v4")
    training_loss(model(*crops())).backward()
    bad = [
        name
        for name, p in model.named_parameters()
        if p.grad is None or not torch.isfinite(p.grad).all() or not (p.grad.abs().sum() > 0)
    ]
    assert bad == []
    assert {name.split(".")[0] for name, _ in model.named_parameters()} == {
        "embedding",
        "flownet",
        "attention",
        "head",
        "rotation",
        "translation",
    }


def test_frozen_flownet_gets_no_gradient_while_the_rest_trains():
    model = tiny_marn("v4")
    model.set_flow_trainable(False)
    training_loss(model(*crops())).backward()
    for name, p in model.named_parameters():
        if name.startswith("flownet."):
            assert not p.requires_grad and p.grad is None, name
        else:
            assert p.grad is not None and p.grad.abs().sum() > 0, name
    model.set_flow_trainable(True)
    assert all(p.requires_grad for p in model.flownet.parameters())


def test_attention_maps_are_non_negative_and_sum_to_one_over_the_crop():
    out = tiny_marn("v4").eval()(*crops())
    attention = out["attention"]
    assert attention.shape == (BATCH, 8, TINY_CROP, TINY_CROP)
    assert (attention >= 0).all()
    torch.testing.assert_close(attention.sum(dim=(2, 3)), torch.ones(BATCH, 8))


def test_fresh_marn_predicts_almost_the_identity_update():
    with torch.no_grad():
        out = tiny_marn("v4").eval()(*crops())
    identity = torch.tensor([[1.0, 0.0, 0.0, 0.0]]).expand(BATCH, 4)
    torch.testing.assert_close(out["delta_quat"], identity, atol=0.02, rtol=0)
    torch.testing.assert_close(out["delta_t"], torch.zeros(BATCH, 3), atol=0.02, rtol=0)


@pytest.mark.parametrize(
    ("variant", "maps", "head_channels"),
    [("v1", None, 2 * 32), ("v2", None, 2 * 32 + 2), ("v3", 1, 32 + 2), ("v4", 8, (32 + 2) * 8)],
)
def test_each_variant_runs_forward_and_backward_with_its_flow_and_attention(variant, maps, head_channels):
    model = tiny_marn(variant)
    out = model(*crops())
    assert out["delta_quat"].shape == (BATCH, 4) and out["delta_t"].shape == (BATCH, 3)
    if variant == "v1":
        assert out["flow"] is None and model.flownet is None
    else:
        assert out["flow"].shape == (BATCH, 2, TINY_CROP, TINY_CROP)
    if maps is None:
        assert out["attention"] is None and model.attention is None
    else:
        assert out["attention"].shape == (BATCH, maps, TINY_CROP, TINY_CROP)
    assert model.head[0][0].in_channels == head_channels
    training_loss(out).backward()
    assert model.embedding.encoder.conv1.weight.grad.abs().sum() > 0


def test_tiny_and_full_configs_have_their_parameter_counts():
    # Builds the full network (about 1 s) but runs no 256 x 256 forward pass.
    torch.manual_seed(0)
    full = MARN(marn_config("full"))
    assert full.config.crop_size == 256 and full.config.d_em == 32
    assert count_parameters(full.embedding.encoder) == TORCHVISION_RESNET18_PARAMETERS - RESNET18_FC_PARAMETERS
    assert full.head[-2].in_features == 8 * 32 * 32
    assert count_parameters(full) == FULL_MARN_PARAMETERS
    assert count_parameters(tiny_marn("v4")) == TINY_MARN_PARAMETERS


def test_marn_rejects_crops_of_another_size_naming_the_config():
    image, render = crops(size=128)
    with pytest.raises(ValueError, match=r"MARN config 'tiny' expects image_crop \(B, 3, 64, 64\)"):
        tiny_marn()(image, render)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"crop_size": 96}, "crop_size must be a positive multiple of 64"),
        ({"variant": "v5"}, "variant must be one of"),
        ({"variant": "v3"}, "variant 'v3' has a single attention map"),
        ({"resnet_width": 0}, "resnet_width must be a positive number"),
    ],
)
def test_config_rejects_bad_fields_naming_them(kwargs, message):
    fields = {"name": "bad", "crop_size": 64, "resnet_width": 0.25, "flownet_width": 0.125} | kwargs
    with pytest.raises(ValueError, match=message):
        MARNConfig(**fields)


# --- warp and orthogonality loss -------------------------------------------------------------


def test_warp_by_flow_samples_features_at_pixel_plus_flow():
    features = torch.arange(2 * 3 * 4 * 5, dtype=torch.float32).view(2, 3, 4, 5)
    torch.testing.assert_close(warp_by_flow(features, torch.zeros(2, 2, 4, 5)), features)
    flow = torch.zeros(2, 2, 4, 5)
    flow[:, 0] = 1.0  # read one pixel to the right
    shifted = warp_by_flow(features, flow)
    torch.testing.assert_close(shifted[..., :-1], features[..., 1:])
    torch.testing.assert_close(shifted[..., -1], torch.zeros(2, 3, 4))  # outside the map reads 0


def test_orthogonality_loss_is_zero_for_one_hot_maps_on_distinct_pixels():
    attention = torch.zeros(BATCH, 3, 4, 4)
    for i, (y, x) in enumerate([(0, 0), (1, 2), (3, 3)]):
        attention[:, i, y, x] = 1.0
    assert orthogonality_loss(attention).item() == 0.0


def test_orthogonality_loss_of_identical_uniform_maps_matches_hand_computation():
    # Sample 0: N = 2 identical uniform maps over P = 4 pixels: A~^T A~ = 1/4 everywhere, so the
    # difference has diagonal -3/4 and off-diagonal 1/4: Frobenius sqrt(2 (9/16) + 2 (1/16)) = sqrt(5) / 2.
    # Sample 1: one-hot on distinct pixels, 0. The batch mean is sqrt(5) / 4.
    attention = torch.zeros(2, 2, 2, 2)
    attention[0] = 0.25
    attention[1, 0, 0, 0] = attention[1, 1, 1, 1] = 1.0
    assert orthogonality_loss(attention).item() == pytest.approx(math.sqrt(5) / 4, rel=1e-6)


# --- ResNet-18 --------------------------------------------------------------------------------


def test_resnet18_at_width_1_has_torchvision_layout_and_parameter_count():
    model = ResNet18()
    assert count_parameters(model) == TORCHVISION_RESNET18_PARAMETERS
    assert count_parameters(ResNet18(num_classes=None)) == TORCHVISION_RESNET18_PARAMETERS - RESNET18_FC_PARAMETERS
    state = model.state_dict()
    assert len(state) == 122  # torchvision's: 20 convs, 20 batch norms x 5 tensors, fc weight and bias
    assert tuple(state["layer2.0.downsample.0.weight"].shape) == (128, 64, 1, 1)
    assert tuple(state["layer4.1.conv2.weight"].shape) == (512, 512, 3, 3)
    assert tuple(state["fc.weight"].shape) == (1000, 512)
    assert model.features(torch.zeros(1, 3, 64, 64)).shape == (1, 512, 2, 2)


def test_resnet_weights_round_trip(tmp_path):
    source = randomise(ResNet18(width=0.25), seed=3).eval()
    path = tmp_path / "resnet18.pth"
    torch.save(source.state_dict(), path)
    target = ResNet18(width=0.25).eval()
    assert "ResNet18" in load_resnet18_weights(target, path)
    for key, value in source.state_dict().items():
        torch.testing.assert_close(target.state_dict()[key], value, rtol=0, atol=0, msg=key)
    images = torch.rand(1, 3, 64, 64)
    torch.testing.assert_close(target(images), source(images))


def test_resnet_encoder_loads_a_classifier_file_without_its_fc(tmp_path):
    source = randomise(ResNet18(width=0.25), seed=4)
    state = {k: v for k, v in source.state_dict().items() if not k.endswith("num_batches_tracked")}  # pre-0.4.1
    path = tmp_path / "imagenet.pth"
    torch.save(state, path)
    encoder = ResNet18(width=0.25, num_classes=None)
    load_resnet18_weights(encoder, path)
    torch.testing.assert_close(encoder.conv1.weight, source.conv1.weight, rtol=0, atol=0)


def test_resnet_weights_of_wrong_shape_raise_naming_the_key(tmp_path):
    state = ResNet18(width=0.25).state_dict()
    state["layer3.0.conv1.weight"] = torch.zeros(8, 8, 3, 3)
    path = tmp_path / "bad.pth"
    torch.save(state, path)
    with pytest.raises(ValueError, match=r"shapes \(1\): layer3\.0\.conv1\.weight \(8, 8, 3, 3\) vs") as err:
        load_resnet18_weights(ResNet18(width=0.25), path)
    assert str(path) in str(err.value)


# --- FlowNetS ---------------------------------------------------------------------------------


@pytest.mark.parametrize(("height", "width"), [(64, 64), (64, 128)])
def test_flownet_flow_has_the_input_crop_size(height, width):
    torch.manual_seed(0)
    flow = FlowNetS(width=0.125)(torch.rand(BATCH, 6, height, width))
    assert flow.shape == (BATCH, 2, height, width)
    assert torch.isfinite(flow).all()


def test_full_width_flownet_has_flownets_channels_kernels_and_strides():
    model = FlowNetS()
    layers = {name: getattr(model, name)[0] for name in model.channels}
    got = {name: (c.out_channels, c.kernel_size[0], c.stride[0]) for name, c in layers.items()}
    assert got == {
        "conv1": (64, 7, 2),
        "conv2": (128, 5, 2),
        "conv3": (256, 5, 2),
        "conv3_1": (256, 3, 1),
        "conv4": (512, 3, 2),
        "conv4_1": (512, 3, 1),
        "conv5": (512, 3, 2),
        "conv5_1": (512, 3, 1),
        "conv6": (1024, 3, 2),
        "conv6_1": (1024, 3, 1),
    }
    assert all(isinstance(getattr(model, name)[1], nn.LeakyReLU) for name in model.channels)
    # FlowNetS's decoder inputs: 1024, then skip + deconv + 2 flow channels.
    predict = [getattr(model, f"predict_flow{k}").in_channels for k in range(6, 1, -1)]
    assert predict == [1024, 1026, 770, 386, 194]
    assert [getattr(model, f"deconv{k}")[0].out_channels for k in range(5, 1, -1)] == [512, 256, 128, 64]


def test_flownet_checkpoint_round_trips_and_a_batch_norm_one_is_rejected(tmp_path):
    source = randomise(FlowNetS(width=0.125), seed=5)
    path = tmp_path / "flownets.pth.tar"
    torch.save({"arch": "flownets", "div_flow": 20, "state_dict": source.state_dict()}, path)
    target = FlowNetS(width=0.125)
    load_flownets_weights(target, path)
    torch.testing.assert_close(target.predict_flow2.weight, source.predict_flow2.weight, rtol=0, atol=0)
    torch.testing.assert_close(target.conv6_1[0].bias, source.conv6_1[0].bias, rtol=0, atol=0)

    with_bn = dict(source.state_dict()) | {"conv1.1.weight": torch.ones(8)}
    torch.save({"state_dict": with_bn}, tmp_path / "flownets_bn.pth.tar")
    with pytest.raises(ValueError, match=r"unexpected keys \(1\): conv1\.1\.weight"):
        load_flownets_weights(target, tmp_path / "flownets_bn.pth.tar")
