"""One optimiser step of the `full` variant: the discriminator learns only from its own loss."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from scfusion_ti.completion.crops import CropSampler
from scfusion_ti.completion.losses import discriminator_gan_loss
from scfusion_ti.completion.shards import SubmapBatch, make_batch
from scfusion_ti.completion.synthetic import blocky_submaps
from scfusion_ti.completion.trainer import Trainer, resolved_precision
from scfusion_ti.labels import FLOOR, TV, WALL


def test_generator_adversarial_term_leaves_discriminator_gradients_alone() -> None:
    trainer = Trainer("full", 0.125, lr=1e-3, betas=(0.5, 0.9), seed=0)
    inputs, target = CropSampler(blocky_submaps(2, 32, seed=1), 24, seed=0).sample(2)
    trainer.discriminator.eval()  # freeze spectral norm's power iteration, so the replay sees the same weights
    trainer._accumulate(torch.from_numpy(inputs), torch.from_numpy(target), share=1.0)
    got = [p.grad.clone() for p in trainer.discriminator.parameters()]
    generator_grads = [p.grad for p in trainer.generator.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in generator_grads)

    for p in trainer.discriminator.parameters():
        p.grad = None
    probabilities = trainer.generator(torch.from_numpy(inputs))
    real = F.one_hot(torch.from_numpy(target), 12).permute(0, 4, 1, 2, 3).float()
    discriminator_gan_loss(trainer.discriminator(real), trainer.discriminator(probabilities.detach())).backward()
    # Only the discriminator's own loss reached its parameters (a leak of the generator's term would add to it).
    for g, expected in zip(got, (p.grad for p in trainer.discriminator.parameters())):
        torch.testing.assert_close(g, expected, rtol=1e-5, atol=1e-8)


def test_crops_keep_the_full_height_and_y_up() -> None:
    data = blocky_submaps(3, 32, seed=4)
    inputs, target = CropSampler(data, 16, seed=2, augment=True).sample(16)
    assert inputs.shape == (16, 2, 16, 32, 16) and target.shape == (16, 16, 32, 16)
    # Flips and the x/z swap never touch y: every full-height crop has its floor slab at y = 0, 1.
    floor = 2
    for t in target:
        ys = np.nonzero(t == floor)[1]
        assert ys.size > 0 and ys.max() <= 1
    cubic, _ = CropSampler(data, 16, seed=2, crop_height=16).sample(2)
    assert cubic.shape == (2, 2, 16, 16, 16)


def test_a_crop_without_augmentation_is_a_window_of_one_submap() -> None:
    data = blocky_submaps(3, 32, seed=4)
    x, t = CropSampler(data, 16, seed=5, augment=False, crop_height=16).sample(1)
    found = any(
        np.array_equal(t[0], data.target[i, a:a + 16, b:b + 16, c:c + 16])
        and np.array_equal(x[0, 1], data.unknown[i, a:a + 16, b:b + 16, c:c + 16])
        and np.array_equal(x[0, 0], data.occupancy[i, a:a + 16, b:b + 16, c:c + 16].astype(np.float32))
        for i in range(3) for a in range(17) for b in range(17) for c in range(17)
    )
    assert found


def test_bf16_autocast_step_tracks_the_float32_step() -> None:
    """Mixed precision changes rounding, not the optimisation: the same seeded step gives nearly the
    same loss, and the weights stay float32. (The generator only: on CPUs without native bf16 the
    discriminator's emulated bf16 gradients are garbage, which is why `auto` avoids bf16 there.)"""
    inputs, target = CropSampler(blocky_submaps(2, 32, seed=1), 24, seed=0).sample(2)
    losses = {}
    for precision in ("fp32", "bf16"):
        trainer = Trainer("gated", 0.125, lr=1e-3, betas=(0.5, 0.9), seed=0, precision=precision)
        steps = [trainer.step([(inputs, target)]) for _ in range(3)]
        assert all(step.applied for step in steps)
        losses[precision] = [step.nll for step in steps]
        assert all(p.dtype == torch.float32 for p in trainer.generator.parameters())
    np.testing.assert_allclose(losses["bf16"], losses["fp32"], rtol=0.05)
    assert losses["bf16"][-1] < losses["bf16"][0]


def test_auto_precision_takes_bf16_only_where_the_cpu_computes_it_natively() -> None:
    # An AVX-512 CPU without the bf16 extensions emulates bf16 slowly and, in torch 2.13, returned
    # garbage conv3d weight gradients in the discriminator: auto must pick fp32 there.
    assert resolved_precision("auto", "cpu", cpu_flags={"avx512f", "avx512bw", "avx512vl"}) == "fp32"
    assert resolved_precision("auto", "cpu", cpu_flags={"avx512f", "amx_bf16", "amx_tile"}) == "bf16"
    assert resolved_precision("auto", "cpu", cpu_flags={"avx512_bf16"}) == "bf16"
    assert resolved_precision("fp32", "cpu", cpu_flags={"amx_bf16"}) == "fp32"
    assert resolved_precision("bf16", "cpu", cpu_flags=set()) == "bf16"


def test_a_step_with_non_finite_gradients_leaves_weights_and_optimiser_untouched() -> None:
    inputs, target = CropSampler(blocky_submaps(2, 32, seed=1), 16, seed=0).sample(2)
    trainer = Trainer("gated", 0.125, lr=1e-3, betas=(0.9, 0.999), seed=0)
    first = next(trainer.generator.parameters())
    before = {k: v.clone() for k, v in trainer.generator.state_dict().items()}
    hook = first.register_hook(lambda grad: torch.full_like(grad, float("inf")))
    losses = trainer.step([(inputs, target)])
    assert not losses.applied and np.isfinite(losses.nll)
    for name, tensor in trainer.generator.state_dict().items():
        assert torch.equal(tensor, before[name]), name
    assert trainer.generator_optimiser.state_dict()["state"] == {}  # Adam took no step

    hook.remove()
    assert trainer.step([(inputs, target)]).applied
    assert not torch.equal(first.detach(), before[next(iter(before))])
    assert all(torch.isfinite(p).all() for p in trainer.generator.parameters())


def _one_tv_block(count: int = 4, size: int = 32) -> SubmapBatch:
    """`count` wall-and-floor sub-maps; only the last holds a tv: 2 x 2 x 2 voxels in a corner."""
    target = np.zeros((count, size, size, size), np.uint8)
    target[:, :, :2] = FLOOR
    target[:, 0] = WALL
    target[-1, size - 2:, 10:12, size - 2:] = TV
    occupancy = np.where(target > 0, 1.0, -1.0).astype(np.float16)
    return make_batch(occupancy, np.zeros_like(target), target, np.arange(count, dtype=np.int64),
                      np.zeros((count, 3)))


def test_balanced_crops_are_centred_on_rare_classes() -> None:
    data = _one_tv_block()
    balanced = CropSampler(data, 16, seed=3, augment=False, crop_height=16, balance=1.0)
    _, targets = balanced.sample(64)
    assert all((t == TV).any() for t in targets)  # every crop holds the only tv
    # Uniform crops: the tv is in 1 sub-map of 4, and a 16^3 window of a 32^3 one covers the corner
    # block with probability (1/17)^2 (x, z) * 7/17 (y: starts 0..16, block at 10, 11): about 0.04 %.
    _, targets = CropSampler(data, 16, seed=3, augment=False, crop_height=16).sample(64)
    assert not any((t == TV).any() for t in targets)
    # Half and half: about half of the crops hold the tv.
    _, targets = CropSampler(data, 16, seed=3, augment=False, crop_height=16, balance=0.5).sample(400)
    assert 0.4 < np.mean([(t == TV).any() for t in targets]) < 0.6


def test_balance_without_rare_classes_samples_uniformly() -> None:
    data = _one_tv_block()
    data = make_batch(data.occupancy, data.unknown, np.where(data.target == TV, WALL, data.target).astype(np.uint8),
                      data.room_seed, data.origin)
    inputs, targets = CropSampler(data, 16, seed=3, balance=1.0).sample(4)
    assert inputs.shape == (4, 2, 16, 32, 16) and not (targets == TV).any()
