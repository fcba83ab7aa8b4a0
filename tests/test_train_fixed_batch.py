"""A fixed, augmented batch through the trainer gives the losses the slower code gave before: the speed-ups
of the loader, the loss and the heap change no number (the values were computed before them, same seeds)."""

import itertools

import numpy as np
import pytest
import torch

from learner.config import LabelConfig, LearnerConfig
from learner.labels import LabelMaker
from learner.objectives import dp_loss
from learner.train import Learner, collate, fresh_model
from tools.bench_train import synthetic_sample

torch.set_num_threads(1)

# (side, m/px, batch): sums of the batch's five tensors, then (total, L_SLP, L_DP, grad norm) of two steps;
# recomputed for the nine BEV layers and D from the road evidence (docs/method.md §2), same seeds: the labels are
# the same, the input and the drivable set are not
REFERENCE = {
    (128, 0.4, 4): (
        (261152.22868026083, 3323.0, 1893.0000097647585, 1893.0, 30490.0),
        [(72.53036499023438, 0.2328040599822998, 2.6891489028930664, 68.88626861572266),
         (70.34747314453125, 0.22570008039474487, 2.637448310852051, 60.8370246887207)],
    ),
    (256, 0.2, 2): (
        (489832.0070145628, 3505.0, 3470.9999953295596, 3471.0, 57650.0),
        [(45.59864807128906, 0.1429634839296341, 2.7096011638641357, 42.9260139465332),
         (44.21260070800781, 0.13855862617492676, 2.6450133323669434, 38.700138092041016)],
    ),
}


@pytest.mark.parametrize("profile", list(REFERENCE))
def test_fixed_batch_losses_match_the_reference(profile: tuple[int, float, int]) -> None:
    side, res, size = profile
    sums, steps = REFERENCE[profile]
    cfg = LearnerConfig(labels=LabelConfig(size_px=side, resolution_m=res))
    rng = np.random.default_rng(0)
    samples = [synthetic_sample(rng) for _ in range(2)]
    maker = LabelMaker(cfg.labels, cfg.augment, train=True)
    batch = collate([maker.make(s, rng) for s in itertools.islice(itertools.cycle(samples), size)])
    # the labels and inputs exactly (integer counts) or to float32 summation order
    assert [float(x.double().sum()) for x in batch] == pytest.approx(sums, rel=1e-7, abs=1e-3)
    learner = Learner(cfg, itertools.repeat(batch), model=fresh_model(cfg))
    for want in steps:
        s = learner.step()
        # first step: the forward and the loss; second: the backward and Adam too (float32, summation order)
        assert (s.loss, s.slp, s.dp, s.grad_norm) == pytest.approx(want, rel=2e-5)


def test_dp_loss_reads_only_labelled_cells() -> None:
    """L_DP on the labelled cells equals the dense formula of docs/method.md §6 over the whole frame."""
    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(3, 36, 16, 16, generator=gen)
    mask = torch.rand(3, 16, 16, generator=gen) < 0.2
    mask[2] = False  # a sample without labels adds 0
    target = torch.softmax(torch.randn(3, 36, 16, 16, generator=gen) * 3, dim=1) * mask[:, None]
    log_w_hat = torch.log_softmax(logits, dim=1)
    kl = (torch.xlogy(target, target) - target * log_w_hat).sum(dim=1)
    dense = ((kl * mask).sum(dim=(1, 2)) / mask.sum(dim=(1, 2)).clamp(min=1)).mean()
    assert dp_loss(logits.contiguous(memory_format=torch.channels_last), target, mask).item() == pytest.approx(
        dense.item(), rel=1e-6)
