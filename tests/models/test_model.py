"""The assembled TensorDict model: keys, shapes, latent handling and input errors."""
from __future__ import annotations

import pytest
import torch
from tensordict.nn import InteractionType, set_interaction_type

from pfp_rl import keys
from pfp_rl.config import TEMPORAL_MODELS, PFPConfig
from pfp_rl.data.synthetic import random_batch
from pfp_rl.models import build_model, parameter_counts

DEBUG = PFPConfig.preset("debug")
PREDICTIONS = (keys.PRED_SEGMENTATION, keys.PRED_DEPTH, keys.PRED_FLOW)


def _predictions(td):
    return torch.cat([td.get(k).flatten(start_dim=td.ndim) for k in PREDICTIONS], dim=-1)


@pytest.mark.parametrize("batch", [(), (2,)])
def test_output_keys_and_shapes(batch):
    model = build_model(DEBUG).eval()
    td = random_batch(DEBUG, batch if batch else ())
    out = model(td)
    d = DEBUG.data
    n_f, (h, w), l = d.future_frames, d.image_size, DEBUG.distribution.latent_dim
    assert out[keys.PRED_SEGMENTATION].shape == (*batch, n_f, d.num_classes, h, w)
    assert out[keys.PRED_DEPTH].shape == (*batch, n_f, 1, h, w)
    assert out[keys.PRED_FLOW].shape == (*batch, n_f, 2, h, w)
    assert out[keys.PRESENT_LOC].shape == out[keys.LATENT].shape == (*batch, l)
    for k in (keys.CONTROL_SPEED, keys.CONTROL_ACCELERATION, keys.CONTROL_STEERING, keys.CONTROL_STEERING_RATE):
        assert out[k].shape == (*batch, 1)
    assert keys.FUTURE_LOC not in out.keys(include_nested=True)  # the present view never looks at the future


def test_inference_needs_only_the_past():
    model = build_model(DEBUG).eval()
    out = model(random_batch(DEBUG, 2, frames=DEBUG.data.past_frames))
    assert out[keys.PRED_SEGMENTATION].shape[1] == DEBUG.data.future_frames


@pytest.mark.parametrize("name", TEMPORAL_MODELS)
def test_every_temporal_model_assembles(name):
    cfg = DEBUG.replace(dynamics={"model": name})
    out = build_model(cfg).eval()(random_batch(cfg, 2))
    assert torch.isfinite(out[keys.PRED_DEPTH]).all()


def test_future_view_samples_from_the_future_distribution():
    model = build_model(DEBUG).eval()
    train_view = model.with_latent_source("future")
    assert train_view.latent_source == "future" and model.latent_source == "present"
    with set_interaction_type(InteractionType.DETERMINISTIC):
        out = train_view(random_batch(DEBUG, 2))
    torch.testing.assert_close(out[keys.LATENT], out[keys.FUTURE_LOC])
    # Views share every weight.
    assert {id(p) for p in train_view.parameters()} == {id(p) for p in model.parameters()}


def test_sampling_mode_is_explicit_not_training_flag():
    model = build_model(DEBUG).train()
    with set_interaction_type(InteractionType.DETERMINISTIC):
        out = model(random_batch(DEBUG, 2))
    torch.testing.assert_close(out[keys.LATENT], out[keys.PRESENT_LOC])
    model.eval()
    a = model(random_batch(DEBUG, 2))[keys.LATENT]
    b = model(random_batch(DEBUG, 2))[keys.LATENT]
    assert not torch.allclose(a, b)  # RANDOM by default, also in eval mode


def test_injected_latent_gives_deterministic_output():
    model = build_model(DEBUG).eval()
    latent = torch.randn(2, DEBUG.distribution.latent_dim)
    a = model(random_batch(DEBUG, 2).set(keys.LATENT, latent))
    b = model(random_batch(DEBUG, 2).set(keys.LATENT, latent.clone()))
    torch.testing.assert_close(_predictions(a), _predictions(b))
    torch.testing.assert_close(a[keys.LATENT], latent)


def test_different_latents_give_different_futures():
    model = build_model(DEBUG).eval()
    latent = torch.randn(2, DEBUG.distribution.latent_dim)
    a = model(random_batch(DEBUG, 2).set(keys.LATENT, latent))
    b = model(random_batch(DEBUG, 2).set(keys.LATENT, latent + 1.0))
    assert not torch.allclose(_predictions(a), _predictions(b))


def test_deterministic_variant_ignores_the_latent():
    cfg = DEBUG.replace(distribution={"probabilistic": False})
    model = build_model(cfg).eval()
    assert model.with_latent_source("future").latent_source == "none"
    a = model(random_batch(cfg, 2).set(keys.LATENT, torch.randn(2, 4)))
    b = model(random_batch(cfg, 2).set(keys.LATENT, torch.randn(2, 4)))
    torch.testing.assert_close(_predictions(a), _predictions(b))
    assert (a[keys.LATENT] == 0).all()
    assert "present" not in model.parts and "future" not in model.parts


def test_dynamics_are_causal_in_the_full_model():
    model = build_model(DEBUG).eval()
    td = random_batch(DEBUG, 1)
    changed = td.clone()
    changed[keys.PIXELS][:, 4] = 255 - changed[keys.PIXELS][:, 4]
    z, z2 = model(td)[keys.DYNAMICS], model(changed)[keys.DYNAMICS]
    torch.testing.assert_close(z[:, :4], z2[:, :4])
    assert not torch.allclose(z[:, 4], z2[:, 4])


def test_action_conditioned_model_follows_the_actions():
    cfg = DEBUG.replace(future={"action_conditioning": True})
    model = build_model(cfg).eval()
    td = random_batch(cfg, 1).set(keys.LATENT, torch.zeros(1, 4))
    left, right = td.clone(), td.clone()
    left[keys.ACTION][..., 1] = -1.0
    right[keys.ACTION][..., 1] = 1.0
    assert not torch.allclose(_predictions(model(left)), _predictions(model(right)))
    with pytest.raises(ValueError, match=r"missing \['action'\]"):
        model(td.exclude(keys.ACTION))


def test_missing_key_says_what_to_pass():
    model = build_model(DEBUG)
    with pytest.raises(ValueError, match=r"missing \['command'\].*Pass 'pixels'"):
        model(random_batch(DEBUG, 2).exclude(keys.COMMAND))


def test_wrong_image_shape_says_expected():
    model = build_model(DEBUG)
    td = random_batch(DEBUG.replace(data={"image_size": (64, 64)}), 2)
    with pytest.raises(ValueError, match=r"'pixels' must be \[\*, S, 3, 32, 32\] for this config, got \(2, 7, 3, 64, 64\)"):
        model(td)


def test_short_sequence_errors():
    model = build_model(DEBUG)
    with pytest.raises(ValueError, match=r"holds 2 frames but this model needs at least 3"):
        model(random_batch(DEBUG, 2, frames=2))
    with pytest.raises(ValueError, match=r"holds 5 frames but this model needs at least 7 \(T \+ N_f"):
        model.with_latent_source("future")(random_batch(DEBUG, 2, frames=5))


def test_unknown_latent_source_lists_choices():
    with pytest.raises(ValueError, match=r"Unknown latent source 'prior'; expected one of \('future', 'present', 'none'\)"):
        build_model(DEBUG).with_latent_source("prior")


def test_unknown_preset_name_in_build_model():
    with pytest.raises(ValueError, match="Unknown preset 'big'"):
        build_model("big")


def test_parameter_counts_cover_every_parameter():
    model = build_model(DEBUG)
    assert sum(parameter_counts(model).values()) == sum(p.numel() for p in model.parameters())
