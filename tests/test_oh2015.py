"""The Oh et al. 2015 baseline: shapes, gradient paths, action conditioning, copy-last start, learning."""

import pytest
import torch

from gantree.models.oh2015 import OhConfig, OhModel

# Small channel counts keep each test well under a second on one core; shapes don't depend on them.
SMALL = dict(conv_channels=(8, 16, 16, 16), hidden=64, factors=64)


def batch(cfg: OhConfig, size: int = 2, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    frames = torch.rand(size, cfg.history * cfg.channels, cfg.frame_height, cfg.frame_width, generator=generator) * 2 - 1
    actions = torch.randint(0, cfg.num_actions, (size, cfg.action_history), generator=generator)
    return frames, actions


@pytest.mark.parametrize("height, width, channels", [(84, 84, 1), (210, 160, 3)])
@pytest.mark.parametrize("predict_change", [True, False])
def test_output_is_one_full_size_frame(height, width, channels, predict_change):
    cfg = OhConfig(frame_height=height, frame_width=width, channels=channels, predict_change=predict_change, **SMALL)
    model = OhModel(cfg)
    frames, actions = batch(cfg)
    predictions = model(frames, actions)
    assert len(predictions) == 1
    assert predictions[0].shape == (2, channels, height, width)
    assert model.sizes_for(height, width) == [(height, width)]
    if not predict_change:
        assert predictions[0].abs().max() <= 1


def test_default_config_is_ohs_and_decodes_exact_sizes():
    cfg = OhConfig()
    assert (cfg.conv_channels, cfg.kernel_sizes, cfg.strides, cfg.hidden, cfg.factors, cfg.action_history) == (
        (64, 128, 128, 128), (8, 6, 6, 4), (2, 2, 2, 2), 2048, 2048, 1)
    assert cfg.encoder_sizes() == [(84, 84), (39, 39), (18, 18), (8, 8), (3, 3)]
    rgb = OhConfig(frame_height=210, frame_width=160, channels=3)
    assert rgb.encoder_sizes()[-1] == (11, 7)
    # Odd sizes exercise output_padding on both axes.
    odd = OhConfig(frame_height=71, frame_width=90, **SMALL)
    assert OhModel(odd)(*batch(odd))[0].shape == (2, 1, 71, 90)


def test_other_frame_size_is_refused():
    model = OhModel(OhConfig(**SMALL))
    frames, actions = torch.zeros(2, 4, 32, 32), torch.zeros(2, 1, dtype=torch.long)
    with pytest.raises(ValueError, match="84x84"):
        model(frames, actions)
    with pytest.raises(ValueError, match="crops"):
        model.sizes_for(32, 32)


def test_gradients_reach_action_embedding_and_encoder():
    cfg = OhConfig(predict_change=False, **SMALL)
    model = OhModel(cfg)
    frames, actions = batch(cfg)
    model(frames, actions)[0].square().sum().backward()
    for parameter in (model.w_a.weight, model.w_enc.weight, model.encoder[0].weight, model.decoder[-1].weight):
        assert parameter.grad is not None and parameter.grad.abs().sum() > 0


def test_prediction_depends_on_action():
    cfg = OhConfig(predict_change=False, **SMALL)
    model = OhModel(cfg)
    frames, actions = batch(cfg)
    with torch.no_grad():
        first = model(frames, actions)[0]
        other = model(frames, (actions + 1) % cfg.num_actions)[0]
    assert (first - other).abs().mean() > 1e-3


def test_only_the_last_action_history_actions_count():
    cfg = OhConfig(action_history=2, predict_change=False, **SMALL)
    model = OhModel(cfg)
    frames, actions = batch(cfg)
    older = torch.randint(0, cfg.num_actions, (2, 3))
    with torch.no_grad():
        assert torch.equal(model(frames, actions)[0], model(frames, torch.cat([older, actions], 1))[0])


def test_untrained_predict_change_model_copies_the_last_frame():
    cfg = OhConfig(channels=3, history=2, **SMALL)
    model = OhModel(cfg)
    frames, actions = batch(cfg)
    assert torch.equal(model(frames, actions)[0], frames[:, -3:])


@pytest.mark.parametrize("predict_change", [True, False])
def test_adam_steps_reduce_l2(predict_change):
    torch.manual_seed(0)
    cfg = OhConfig(frame_height=52, frame_width=52, history=2, num_actions=3, predict_change=predict_change, **SMALL)
    model = OhModel(cfg)
    # Structured: a bright square on a dark background that the action moves left, stays, or moves right.
    frames = torch.full((12, 2, 52, 52), -1.0)
    target = torch.full((12, 1, 52, 52), -1.0)
    actions = torch.arange(12).remainder(3)[:, None]
    for index in range(12):
        row, col = 6 + 3 * index, 10 + 2 * index
        frames[index, :, row:row + 6, col:col + 6] = 1.0
        shift = 4 * (actions[index, 0].item() - 1)
        target[index, :, row:row + 6, col + shift:col + shift + 6] = 1.0
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(40):
        loss = (model(frames, actions)[0] - target).square().mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < 0.8 * losses[0]


def test_config_round_trips_and_cpu_preset():
    cfg = OhConfig.cpu(frame_height=210, frame_width=160, channels=3)
    assert (cfg.conv_channels, cfg.hidden, cfg.factors, cfg.channels) == ((32, 64, 64, 64), 1024, 1024, 3)
    assert OhConfig(**cfg.to_dict()) == cfg


@pytest.mark.parametrize("overrides, message", [
    (dict(history=0), "history"),
    (dict(action_history=0), "action_history"),
    (dict(num_actions=0), "num_actions"),
    (dict(channels=0), "channels"),
    (dict(factors=0), "factors"),
    (dict(conv_channels=(64, 128)), "one entry per convolution"),
    (dict(conv_channels=()), "at least one"),
    (dict(strides=(2, 0, 2, 2)), "strides"),
    (dict(paddings=(0, 6, 1, 0)), "paddings"),
    (dict(frame_height=16, frame_width=16), "too small"),
])
def test_bad_configs_raise(overrides, message):
    with pytest.raises(ValueError, match=message):
        OhConfig(**overrides)


def test_wrong_inputs_raise():
    cfg = OhConfig(action_history=2, **SMALL)
    model = OhModel(cfg)
    frames, actions = batch(cfg)
    with pytest.raises(ValueError, match="input channels"):
        model(frames[:, :2], actions)
    with pytest.raises(ValueError, match="actions"):
        model(frames, actions[:, :1])
