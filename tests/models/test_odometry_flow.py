"""The odometry path (decoder.odometry): the closed-form calibration, and the model's flow at step 0."""
import pytest
import torch

from pfp_rl.config.pfp_config import PFPConfig
from pfp_rl.data.synthetic import random_batch
from pfp_rl.models.odometry_flow import OdometryFlow, odometry_features
from pfp_rl.models.pfp_model import build_model
from pfp_rl.models.rigid_flow import fit_rigid_motion, rigid_flow_field

SIZE = (16, 16)
# angle per (m/s * tan(steering)), dx, dy per m/s: the shape of what highway-env's bicycle model gives
TRUE_MAP = torch.tensor([[0.0, -0.04], [0.0, -0.7], [0.27, 0.0]])


def _frames(n: int = 12, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    speed = torch.rand(n, 1, generator=g) * 10
    steering = (torch.rand(n, 1, generator=g) - 0.5) * 0.3
    flow = rigid_flow_field(odometry_features(speed, steering) @ TRUE_MAP.T, SIZE)
    return speed, steering, flow


def test_fit_rigid_motion_recovers_a_small_rotation_and_a_translation():
    motion = torch.tensor([[0.02, -0.5, 1.25]])
    fitted = fit_rigid_motion(rigid_flow_field(motion, SIZE), torch.ones(1, *SIZE))
    assert torch.allclose(fitted, motion, atol=2e-3)


def test_calibration_recovers_the_map_that_made_the_flows():
    speed, steering, flow = _frames()
    head = OdometryFlow(output_size=SIZE)
    error = head.calibrate_(speed, steering, flow, torch.ones(len(speed), *SIZE, dtype=torch.bool))
    assert torch.allclose(head.motion.weight, TRUE_MAP, atol=5e-3)
    assert error < 0.02
    assert torch.allclose(head(speed, steering), flow, atol=0.03)


def test_calibration_ignores_pixels_outside_the_static_mask():
    speed, steering, flow = _frames()
    static = torch.ones(len(speed), *SIZE, dtype=torch.bool)
    static[:, 2:6, 2:6] = False
    flow = flow.clone()
    flow[:, :, 2:6, 2:6] = 25.0  # a car driving off on its own
    head = OdometryFlow(output_size=SIZE)
    head.calibrate_(speed, steering, flow, static)
    assert torch.allclose(head.motion.weight, TRUE_MAP, atol=5e-3)


def test_calibration_refuses_frames_without_static_pixels():
    speed, steering, flow = _frames(n=3)
    with pytest.raises(ValueError, match="at least two frames"):
        OdometryFlow(output_size=SIZE).calibrate_(speed, steering, flow, torch.zeros(3, *SIZE, dtype=torch.bool))


def _odometry_model(odometry_map: torch.Tensor | None = None, controls: str = "next"):
    config = PFPConfig.preset("debug").replace(
        decoder={"present_path": "warp", "pinned_class": 4, "odometry": True, "odometry_controls": controls})
    torch.manual_seed(0)
    model = build_model(config).eval()
    if odometry_map is not None:
        model.parts["odometry"].motion.weight.data.copy_(odometry_map)
    return model, config


def test_an_untrained_odometry_model_predicts_the_odometry_flow_at_every_horizon():
    model, config = _odometry_model(TRUE_MAP)
    batch = random_batch(config, 2)
    t = config.data.present_index
    with torch.no_grad():
        out = model(batch.clone())
        keep = model.present_path.anchor(batch["pixels"], batch["speed"], batch["steering"])["keep"]
    expected = rigid_flow_field(odometry_features(batch["speed"][:, t], batch["steering"][:, t]) @ TRUE_MAP.T,
                                tuple(config.data.image_size)) * keep
    flow = out["prediction", "flow"]
    assert flow.abs().max() > 0.5
    for i in range(config.data.future_frames):
        torch.testing.assert_close(flow[:, i], expected)


def test_the_odometry_path_reads_the_present_frame_only():
    model, config = _odometry_model(TRUE_MAP)
    batch = random_batch(config, 2)
    t = config.data.present_index
    with torch.no_grad():
        reference = model(batch.clone())["prediction", "flow"]
        future = batch.clone()
        future["speed"][:, t + 1:] += 5.0
        future["steering"][:, t + 1:] = 0.3
        assert torch.equal(model(future)["prediction", "flow"], reference)  # causal: the future is not read
        present = batch.clone()
        present["speed"][:, t] += 5.0
        assert not torch.allclose(model(present)["prediction", "flow"], reference)


def test_with_the_last_controls_the_odometry_reads_frame_t_minus_1_only():
    # frame i's speed and steering are those applied from i to i+1: the ones of t are the ego's next
    # decision, not known at t; "last" reads t-1's, which brought the ego to the present frame
    model, config = _odometry_model(TRUE_MAP, controls="last")
    batch = random_batch(config, 2)
    t = config.data.present_index
    with torch.no_grad():
        flow = model(batch.clone())["prediction", "flow"]
        keep = model.present_path.anchor(batch["pixels"], batch["speed"], batch["steering"])["keep"]
        expected = rigid_flow_field(odometry_features(batch["speed"][:, t - 1], batch["steering"][:, t - 1])
                                    @ TRUE_MAP.T, tuple(config.data.image_size)) * keep
        torch.testing.assert_close(flow[:, 0], expected)
        next_control = batch.clone()
        next_control["speed"][:, t:] += 5.0
        next_control["steering"][:, t:] = 0.3
        assert torch.equal(model(next_control)["prediction", "flow"], flow)


LAST = {"present_path": "warp", "pinned_class": 4, "odometry": True, "odometry_controls": "last"}


@pytest.mark.parametrize("change, match", [
    (dict(decoder={**LAST, "odometry_controls": "now"}), r"Unknown decoder.odometry_controls 'now'; expected one of"),
    (dict(decoder=LAST, data={"past_frames": 1, "control_horizon": 1}),
     r"odometry_controls='last' reads frame t-1's .*data.past_frames >= 2, got 1"),
])
def test_the_controls_the_odometry_reads_are_checked(change, match):
    with pytest.raises(ValueError, match=match):
        PFPConfig.preset("debug").replace(**change)
    assert PFPConfig.preset("debug").replace(decoder=LAST).decoder.odometry_lag == 1
    assert PFPConfig.preset("debug").decoder.odometry_lag == 0  # "next", as models from before the option


def test_an_odometry_model_says_what_it_needs_without_speed():
    model, config = _odometry_model()
    with pytest.raises(ValueError, match="'speed' and 'steering'"):
        model(random_batch(config, 1).exclude("speed"))


def test_odometry_needs_the_warp_path():
    with pytest.raises(ValueError, match="decoder.odometry=True needs decoder.present_path='warp'"):
        PFPConfig.preset("debug").replace(decoder={"odometry": True})


def test_with_detach_warp_only_the_flow_loss_trains_the_flow_the_present_moves_along():
    def flow_gradient(detach_warp: bool) -> tuple[float, float]:
        config = PFPConfig.preset("debug").replace(
            decoder={"present_path": "warp", "pinned_class": 4, "rigid_flow": True, "detach_warp": detach_warp})
        torch.manual_seed(0)
        model = build_model(config)
        model.parts["rigid_flow"].motion.bias.data.fill_(0.5)  # a moving scene, so the warp depends on the flow
        out = model(random_batch(config, 2))
        bias = model.parts["rigid_flow"].motion.bias
        seg = torch.autograd.grad(out["prediction", "segmentation"].square().sum(), bias, retain_graph=True,
                                  allow_unused=True)[0]
        flow = torch.autograd.grad(out["prediction", "flow"].square().sum(), bias)[0]
        return 0.0 if seg is None else seg.abs().sum().item(), flow.abs().sum().item()

    seg_joint, flow_joint = flow_gradient(False)
    seg_detached, flow_detached = flow_gradient(True)
    assert seg_joint > 0 and seg_detached == 0.0
    assert flow_detached == pytest.approx(flow_joint) and flow_detached > 0


def test_a_frozen_odometry_map_stays_as_calibrated_while_the_rest_trains():
    config = PFPConfig.preset("debug").replace(
        decoder={"present_path": "warp", "pinned_class": 4, "odometry": True, "freeze_odometry": True})
    torch.manual_seed(0)
    model = build_model(config)
    head = model.parts["odometry"]
    head.motion.weight.data.copy_(TRUE_MAP)  # what calibrate_ writes
    assert not head.motion.weight.requires_grad
    out = model(random_batch(config, 2))
    out["prediction", "flow"].square().sum().backward()
    assert head.motion.weight.grad is None and torch.equal(head.motion.weight, TRUE_MAP)
    assert model.parts["decoders"].flow.head.bias.grad.abs().sum() > 0  # the corrections still learn
    with pytest.raises(ValueError, match="set decoder.odometry=true too"):
        PFPConfig.preset("debug").replace(decoder={"present_path": "warp", "freeze_odometry": True})
