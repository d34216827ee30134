"""The completion network: architecture (parameter counts by hand), shapes, softmax, gating, discriminator."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from scfusion_ti.completion.discriminator import PatchDiscriminator
from scfusion_ti.completion.layers import GatedConv3d, Res3D
from scfusion_ti.completion.network import CompletionNet, count_parameters, scaled


def _gated_width1_by_hand() -> int:
    # Each gated conv holds two bias-free convs (feature and gate): 2 * cin * cout * k^3.
    def gated(cin: int, cout: int, k: int) -> int:
        return 2 * cin * cout * k**3

    stem = gated(2, 16, 7) + gated(16, 32, 3) + 2 * gated(32, 32, 3) + gated(32, 64, 3)
    branches = gated(64, 64, 3) + (64 * 64 * 27 + 64)  # gated + plain with bias
    stages = 3 * (gated(64, 64, 3) + gated(64, 64, 3))
    upsample = 192 * 64 * 4**3
    head = gated(66, 128, 1) + gated(128, 128, 1) + gated(128, 12, 1)
    return stem + branches + stages + upsample + head


def _base_width1_by_hand() -> int:
    def plain(cin: int, cout: int, k: int) -> int:
        return cin * cout * k**3

    stem = plain(1, 16, 7) + plain(16, 32, 3) + 2 * plain(32, 32, 3) + plain(32, 64, 3)
    branches = plain(64, 64, 3) + (64 * 64 * 27 + 64)
    stages = 6 * plain(64, 64, 3)
    head = plain(65, 128, 1) + plain(128, 128, 1) + plain(128, 12, 1)
    return stem + branches + stages + 192 * 64 * 4**3 + head


def test_parameter_counts_match_the_architecture() -> None:
    assert count_parameters(CompletionNet("gated", 1.0)) == _gated_width1_by_hand() == 2_768_896
    assert count_parameters(CompletionNet("full", 1.0)) == 2_768_896  # same generator
    assert count_parameters(CompletionNet("base", 1.0)) == _base_width1_by_hand()


def test_width_scales_channels_with_a_floor_of_one() -> None:
    assert [scaled(c, 0.5) for c in (16, 32, 64, 128)] == [8, 16, 32, 64]
    assert scaled(16, 0.01) == 1
    narrow = CompletionNet("gated", 0.5)
    assert narrow.stem[0].feature.out_channels == 8 and narrow.upsample.in_channels == 96
    assert narrow.head[-1].feature.out_channels == 12  # the classes never scale


@pytest.mark.parametrize(("variant", "shape"), [
    ("gated", (64, 64, 64)), ("full", (32, 32, 32)), ("base", (16, 32, 24)),
])
def test_output_is_a_softmax_of_the_input_size(variant: str, shape: tuple[int, int, int]) -> None:
    torch.manual_seed(0)
    net = CompletionNet(variant, 0.125).eval()
    x = torch.rand((1, net.in_channels) + shape) * 2 - 1
    with torch.inference_mode():
        y = net(x)
    assert y.shape == (1, 12) + shape
    assert torch.all(y >= 0)
    torch.testing.assert_close(y.sum(dim=1), torch.ones((1,) + shape), atol=1e-5, rtol=0)


@pytest.mark.parametrize(("variant", "shape"), [("gated", (32, 32, 32)), ("base", (18, 20, 22))])
def test_inference_path_equals_the_autograd_path(variant: str, shape: tuple[int, int, int]) -> None:
    # Inference runs channels-last, forced oneDNN, in-place ops and the chunked head (whose last
    # chunk is partial for 18 x 20 x 22 voxels); training runs the plain modules. Same numbers.
    torch.manual_seed(3)
    net = CompletionNet(variant, 0.25)
    x = torch.rand((1, net.in_channels) + shape) * 2 - 1
    with torch.inference_mode():
        fast = net(x)
    reference = net(x)
    assert reference.requires_grad and not fast.requires_grad
    torch.testing.assert_close(fast, reference.detach(), atol=2e-5, rtol=1e-4)


def test_input_contract_is_checked() -> None:
    net = CompletionNet("gated", 0.125)
    with pytest.raises(ValueError, match="even"):
        net(torch.zeros(1, 2, 16, 16, 15))
    with pytest.raises(ValueError, match="2"):
        net(torch.zeros(1, 1, 16, 16, 16))
    assert CompletionNet("base", 0.125).in_channels == 1


def test_closed_gate_outputs_zero() -> None:
    torch.manual_seed(0)
    layer = GatedConv3d(3, 4, 3)
    x = torch.rand(1, 3, 8, 8, 8) + 0.1  # positive, so a negative gate weight closes every gate
    with torch.no_grad():
        layer.gate.weight.fill_(-1000.0)
        assert torch.sigmoid(layer.gate(x)).max() == 0.0
        assert torch.count_nonzero(layer(x)) == 0


def test_open_gate_is_a_normalised_leaky_convolution() -> None:
    torch.manual_seed(1)
    layer = GatedConv3d(3, 4, 3)
    x = torch.rand(1, 3, 8, 8, 8) + 0.1
    with torch.no_grad():
        layer.gate.weight.fill_(1000.0)
        features = F.leaky_relu(F.conv3d(x, layer.feature.weight, padding=1), 0.2)
        mean = features.mean(dim=(2, 3, 4), keepdim=True)
        var = features.var(dim=(2, 3, 4), unbiased=False, keepdim=True)
        expected = (features - mean) / torch.sqrt(var + 1e-5)
        torch.testing.assert_close(layer(x), expected, atol=1e-5, rtol=1e-4)


def test_res3d_converts_channels_and_keeps_size() -> None:
    block = Res3D(True, 4, 8, convs=3)
    assert block(torch.rand(2, 4, 6, 6, 6)).shape == (2, 8, 6, 6, 6)
    gated_convs = [m for m in block.modules() if isinstance(m, GatedConv3d)]
    assert len(gated_convs) == 3


def test_discriminator_is_patchgan_with_spectral_norm() -> None:
    torch.manual_seed(0)
    disc = PatchDiscriminator(0.25)
    x = torch.softmax(torch.randn(2, 12, 32, 32, 32), dim=1)
    # 32 -> 16 -> 8 -> 4 (k4 s2 p1), -> 3 -> 2 (k4 s1 p1)
    assert disc(x).shape == (2, 1, 2, 2, 2)
    convs = [m for m in disc.modules() if isinstance(m, torch.nn.Conv3d)]
    assert [c.out_channels for c in convs] == [16, 32, 64, 128, 1]
    for _ in range(5):
        disc(x)  # power iterations happen in train mode
    for conv in convs:  # spectral norm keeps each layer's largest singular value at about 1
        sigma = torch.linalg.matrix_norm(conv.weight.detach().reshape(conv.out_channels, -1), ord=2)
        assert float(sigma) == pytest.approx(1.0, abs=0.1)
    with pytest.raises(ValueError, match="24"):
        disc(torch.zeros(1, 12, 16, 16, 16))


def test_same_seed_same_weights() -> None:
    torch.manual_seed(7)
    a = CompletionNet("gated", 0.25).state_dict()
    torch.manual_seed(7)
    b = CompletionNet("gated", 0.25).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
