"""Metrics of section 4.2 against hand-computed values on tiny tensors."""
from __future__ import annotations

import math

import pytest
import torch

from pfp_rl.evaluation.metrics import (
    DDM_DISTANCES,
    PER_IMAGE_DISTANCES,
    auroc,
    balanced_control_mae,
    differential_entropy,
    diversity_distance,
    epe,
    epe_per_image,
    iou,
    m_perception,
    segmentation_distance,
    segmentation_distance_per_image,
    silog,
    silog_per_image,
)


def test_iou_accumulates_over_the_batch_and_skips_absent_classes():
    # image 1: pred [0, 0] vs target [0, 1]; image 2: pred [1, 1] vs target [1, 1]; class 2 absent
    pred = torch.tensor([[[0, 0]], [[1, 1]]])
    target = torch.tensor([[[0, 1]], [[1, 1]]])
    per_class, mean = iou(pred, target, 3)
    # class 0: I = 1, U = 2 + 1 - 1 = 2; class 1: I = 2, U = 2 + 3 - 2 = 3
    torch.testing.assert_close(per_class[:2], torch.tensor([1 / 2, 2 / 3]))
    assert math.isnan(per_class[2])
    torch.testing.assert_close(mean, torch.tensor((1 / 2 + 2 / 3) / 2))  # per-image mean would be 0.625


def test_iou_valid_mask_and_bad_labels():
    pred = torch.tensor([[[0, 0]], [[1, 1]]])
    target = torch.tensor([[[0, -1]], [[1, 1]]])
    valid = target >= 0
    per_class, mean = iou(pred, target, 2, valid=valid)
    torch.testing.assert_close(per_class, torch.tensor([1.0, 1.0]))
    with pytest.raises(ValueError, match=r"target holds classes -1\.\.1 at valid pixels; expected \[0, 1\]"):
        iou(pred, target, 2)


def test_silog_hand_value_scale_invariant_and_masked():
    # R = [0, 1, 2]: sqrt(mean(R^2) - mean(R)^2) = sqrt(5/3 - 1)
    pred = torch.tensor([1.0, math.e, math.e**2, 9.0]).view(1, 1, 1, 4)
    target = torch.tensor([1.0, 1.0, 1.0, 0.0]).view(1, 1, 1, 4)
    valid = target > 0
    torch.testing.assert_close(silog(pred, target, valid), torch.tensor(math.sqrt(2 / 3)))
    torch.testing.assert_close(silog(4.0 * pred, target, valid), torch.tensor(math.sqrt(2 / 3)))
    torch.testing.assert_close(silog(pred[..., :3], pred[..., :3]), torch.tensor(0.0))
    with pytest.raises(ValueError, match="no valid pixels"):
        silog(pred, target, torch.zeros_like(valid))


def test_epe_hand_value():
    # errors (3, 4) -> 5 and (1, 0) -> 1
    pred = torch.tensor([[3.0, 1.0], [4.0, 0.0]]).view(1, 2, 1, 2)
    target = torch.zeros(1, 2, 1, 2)
    torch.testing.assert_close(epe(pred, target, torch.ones(1, 1, 1, 2, dtype=torch.bool)), torch.tensor(3.0))
    torch.testing.assert_close(epe(pred, target, torch.tensor([True, False]).view(1, 1, 1, 2)), torch.tensor(5.0))


def test_m_perception():
    # seg +20 %, depth -20 %, flow -25 %: (20 + 20 + 25) / 3
    model = {"segmentation": 0.6, "depth": 0.8, "flow": 1.5}
    baseline = {"segmentation": 0.5, "depth": 1.0, "flow": 2.0}
    assert m_perception(model, baseline) == pytest.approx(65 / 3)
    assert m_perception(baseline, baseline) == 0
    with pytest.raises(ValueError, match="exactly the keys"):
        m_perception({"seg": 0.6, "depth": 0.8, "flow": 1.5}, baseline)


def test_diversity_distance_ordered_distinct_pairs():
    def l1(a, b, valid):
        return (a - b).abs().mean()

    samples, target = torch.tensor([[0.0], [1.0], [3.0]]), torch.tensor([1.0])
    # min_s |Y - S| = 0; pairs: |0-1| = 1, |0-3| = 3, |1-3| = 2, each in both orders: mean 2
    torch.testing.assert_close(diversity_distance(samples, target, l1), torch.tensor(-2.0))
    with pytest.raises(ValueError, match="Draw at least two futures"):
        diversity_distance(samples[:1], target, l1)


def test_ddm_distances_of_the_paper():
    a, b = torch.tensor([[[0, 1]]]), torch.tensor([[[0, 0]]])
    # IoU: class 0 = 1/2, class 1 = 0 -> mean 1/4; classes beyond the labels do not change it
    torch.testing.assert_close(segmentation_distance(a, b), torch.tensor(0.75))
    torch.testing.assert_close(segmentation_distance(a, b), 1 - iou(a, b, 6)[1])
    depth = torch.rand(3, 2, 1, 4, 4) + 0.5  # M = 3 futures of 2 frames
    flow = torch.randn(3, 2, 2, 4, 4)
    for name, samples in (("depth", depth), ("flow", flow)):
        ddm = diversity_distance(samples, samples[0], DDM_DISTANCES[name])
        assert ddm < 0  # exact match (min = 0) minus a positive spread
    assert DDM_DISTANCES["segmentation"] is segmentation_distance


def test_balanced_control_mae_bins():
    # steering [0, 0, 0, 1], two equal-width bins split at 0.5: bin errors 1 and 3 -> 2 (plain MAE 1.5)
    error_target = torch.zeros(4)
    pred = torch.tensor([1.0, -1.0, 1.0, 3.0])
    steering = torch.tensor([0.0, 0.0, 0.0, 1.0])
    torch.testing.assert_close(balanced_control_mae(pred, error_target, steering, bins=2), torch.tensor(2.0))
    torch.testing.assert_close(balanced_control_mae(pred, error_target, steering, bins=3), torch.tensor(2.0))
    # range (-1, 1), split at 0: bins are [low, edge), so every sample lands in the upper bin
    mae = balanced_control_mae(pred, error_target, steering, bins=2, steering_range=(-1.0, 1.0))
    torch.testing.assert_close(mae, torch.tensor(1.5))
    with pytest.raises(ValueError, match="must be non-empty \\[N\\]"):
        balanced_control_mae(pred.view(2, 2), error_target.view(2, 2), steering.view(2, 2))


def test_differential_entropy():
    # sigma = 1 per dim: 0.5 (1 + log 2 pi) each; sigma (2, 0.5): log 2 + log 0.5 = 0 extra
    unit = 0.5 * (1 + math.log(2 * math.pi))
    out = differential_entropy(torch.tensor([[1.0, 1.0], [2.0, 0.5], [math.e, math.e]]))
    torch.testing.assert_close(out, torch.tensor([2 * unit, 2 * unit, 2 * unit + 2]))
    scale = torch.rand(5, 3) + 0.1
    expected = torch.distributions.Normal(torch.zeros(5, 3), scale).entropy().sum(-1)
    torch.testing.assert_close(differential_entropy(scale), expected)


def test_auroc_ranks_and_ties():
    # positives score 0.35 (rank 2) and 0.8 (rank 4): (6 - 2 * 3 / 2) / (2 * 2) = 0.75
    assert auroc(torch.tensor([0.1, 0.4, 0.35, 0.8]), torch.tensor([0, 0, 1, 1])) == pytest.approx(0.75)
    assert auroc(torch.tensor([0.5, 0.5]), torch.tensor([False, True])) == pytest.approx(0.5)
    # (positive, negative) pairs: (0.4, 0.1) = 1, (0.4, 0.4) tie = 1/2, (0.9, 0.1) = (0.9, 0.4) = 1
    assert auroc(torch.tensor([0.1, 0.4, 0.4, 0.9]), torch.tensor([0, 0, 1, 1])) == pytest.approx(3.5 / 4)
    with pytest.raises(ValueError, match="needs positives and negatives"):
        auroc(torch.tensor([0.1, 0.2]), torch.tensor([1, 1]))


def _random_images(n: int = 5, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    labels = lambda: torch.randint(0, 4, (n, 6, 7), generator=g)  # noqa: E731
    depth = lambda: torch.rand(n, 1, 6, 7, generator=g) * 50 + 0.5  # noqa: E731
    flow = lambda: torch.randn(n, 2, 6, 7, generator=g)  # noqa: E731
    valid = torch.rand(n, 1, 6, 7, generator=g) > 0.3
    valid[1] = False  # an image without a single valid pixel
    return labels, depth, flow, valid


def test_per_image_metrics_equal_the_scalar_ones_image_by_image():
    labels, depth, flow, valid = _random_images()
    cases = [(silog_per_image, silog, depth(), depth(), valid),
             (epe_per_image, epe, flow(), flow(), valid),
             (segmentation_distance_per_image, segmentation_distance, labels(), labels(), valid[:, 0])]
    for batched, scalar, a, b, mask in cases:
        out = batched(a, b, mask)
        assert out.shape == (5,)
        assert math.isnan(out[1]), batched.__name__  # no valid pixel -> NaN, left out of means
        for i in (0, 2, 3, 4):
            assert out[i].item() == pytest.approx(scalar(a[i : i + 1], b[i : i + 1], mask[i : i + 1]).item(),
                                                  rel=1e-5, abs=1e-6), batched.__name__
    assert PER_IMAGE_DISTANCES["depth"] is silog_per_image


def test_per_image_segmentation_distance_by_hand():
    a = torch.tensor([[[0, 1], [1, 1]], [[2, 2], [2, 2]]])
    b = torch.tensor([[[0, 1], [0, 1]], [[2, 2], [2, 2]]])
    # image 0: class 0 IoU 1/2, class 1 IoU 2/3 -> 1 - 7/12; image 1: identical -> 0
    torch.testing.assert_close(segmentation_distance_per_image(a, b), torch.tensor([5 / 12, 0.0]))


def test_per_image_ddm_equals_the_scalar_ddm():
    labels, depth, flow, valid = _random_images(seed=1)
    samples, target = depth().unsqueeze(0).expand(3, -1, -1, -1, -1) * torch.rand(3, 5, 1, 1, 1) + 0.1, depth()
    out = diversity_distance(samples, target, silog_per_image, valid=valid)
    assert math.isnan(out[1])
    for i in (0, 2, 3, 4):
        expected = diversity_distance(samples[:, i : i + 1], target[i : i + 1], silog, valid=valid[i : i + 1])
        assert out[i].item() == pytest.approx(expected.item(), rel=1e-4, abs=1e-6)
    with pytest.raises(ValueError, match="at least two futures"):
        diversity_distance(samples[:1], target, silog_per_image, valid=valid)
