"""The familiarity gate of the ego's forecast (pfp_rl.models.familiarity): open before it is fitted, the Mahalanobis
distance by hand, the weight's ramp between its two thresholds, and what it refuses to fit."""
import math

import pytest
import torch

from pfp_rl.models.familiarity import FamiliarityGate


def _constant_maps(values: torch.Tensor) -> torch.Tensor:
    """z [N, C, 3, 3] whose channel means are ``values`` [N, C]."""
    return values[:, :, None, None].expand(-1, -1, 3, 3).clone()


def test_an_unfitted_gate_is_open_everywhere():
    gate = FamiliarityGate(3)
    assert not gate.fitted
    assert gate(torch.randn(4, 3, 2, 2) * 100).tolist() == [1.0] * 4


def test_the_distance_by_hand_and_the_ramp_between_the_thresholds():
    gate = FamiliarityGate(2)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(4000, 2, generator=g) * torch.tensor([1.0, 3.0]) + torch.tensor([2.0, -1.0])
    thresholds = gate.fit(_constant_maps(x), full_quantile=0.5, none_quantile=0.9, ridge=0.0)
    mean, cov = x.mean(0), torch.cov(x.T)
    point = torch.tensor([[3.0, 2.0]])
    by_hand = ((point - mean) @ torch.linalg.inv(cov) @ (point - mean).T).item()  # about 1 + 1 = 2
    assert gate.distance(_constant_maps(point)).item() == pytest.approx(by_hand, rel=1e-5)
    # chi-square with 2 dof: median 1.386, 90th percentile 4.605
    assert thresholds["full_below"] == pytest.approx(2 * math.log(2), rel=0.1)
    assert thresholds["none_above"] == pytest.approx(-2 * math.log(0.1), rel=0.1)
    gate.full_below.fill_(1.0)
    gate.none_above.fill_(3.0)
    weights = gate(_constant_maps(mean + torch.tensor([[0.5, 0.0], [math.sqrt(cov[0, 0]) * math.sqrt(2.0), 0.0],
                                                       [10.0, 10.0]])))
    assert weights[0].item() == 1.0 and weights[2].item() == 0.0
    assert weights[1].item() == pytest.approx(0.5, abs=0.02)  # distance about 2: half-way from 1 to 3


def test_fit_refuses_too_few_windows_and_bad_quantiles():
    gate = FamiliarityGate(4)
    with pytest.raises(ValueError, match=r"N > C = 4"):
        gate.fit(torch.zeros(4, 4, 2, 2))
    with pytest.raises(ValueError, match="0 < full_quantile < none_quantile <= 1"):
        gate.fit(torch.randn(50, 4, 2, 2), full_quantile=0.99, none_quantile=0.95)
