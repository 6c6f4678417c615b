"""The registry of dynamics model kinds (gantree.models.kinds): every place reaches the kinds through it."""

from pathlib import Path
from typing import get_args, get_type_hints

import pytest
import torch

from gantree.checkpoints import CheckpointError
from gantree.configs import TrainModelConfig
from gantree.errors import UsageError
from gantree.models.kinds import MODEL_KINDS, model_kind
from gantree.models.learned import GeneratorDynamics, load_dynamics
from gantree.models.multiscale import MultiScaleDiscriminator
from gantree.shipped import SHIPPED
from gantree.training.dynamics import PRESETS, model_configs, resolve_config

SHAPE = dict(frame_height=84, frame_width=84, channels=1, history=4, num_actions=6)
META = {"frame_shape": [84, 84], "action_meanings": ["NOOP"] * 6}


def test_the_registry_lists_every_kind_and_every_option_takes_its_names():
    from gantree.experiment_config import ModelsSection
    from gantree.report.scan import MODEL_NOTES, MODEL_ORDER

    assert list(MODEL_KINDS) == ["gan", "mathieu", "l2", "oh"]
    assert get_args(get_type_hints(TrainModelConfig)["model"]) == tuple(MODEL_KINDS)
    assert get_args(get_args(get_type_hints(ModelsSection)["train"])[0]) == tuple(MODEL_KINDS)
    assert MODEL_ORDER == (*MODEL_KINDS, "copy_last")
    assert all(MODEL_NOTES[name] == kind.description and "\n" not in kind.description
               for name, kind in MODEL_KINDS.items())
    assert [n for n, k in MODEL_KINDS.items() if k.adversarial] == ["gan", "mathieu"]
    assert [n for n, k in MODEL_KINDS.items() if not k.takes_actions] == ["mathieu"]


@pytest.mark.parametrize("name", list(MODEL_KINDS))
def test_each_kind_builds_trains_its_way_and_predicts_a_frame(name, tmp_path):
    """train-model's config for the kind (tiny preset) builds a generator that predicts a uint8 frame of
    the data's shape; adversarial kinds get a discriminator that scores each of its scales."""
    kind = model_kind(name)
    cfg = resolve_config(TrainModelConfig(data=tmp_path, out=tmp_path / "run", model=name, preset="tiny"))
    assert cfg.action_history == (2 if kind.takes_actions else 0)
    generator_cfg, discriminator_cfg = model_configs(cfg, META)
    assert isinstance(generator_cfg, kind.config_class()) and generator_cfg.action_history == cfg.action_history
    assert (discriminator_cfg is not None) == kind.adversarial
    generator = kind.build(generator_cfg)
    assert type(kind.build(generator_cfg.to_dict())) is type(generator)  # a checkpoint stores the dict
    dynamics = GeneratorDynamics(generator, name, bf16=False)
    frames = torch.randint(0, 256, (3, 4, 84, 84), dtype=torch.uint8)
    step = dynamics.step(frames, torch.randint(0, 6, (3, 2)))
    assert step.next_frame.shape == (3, 84, 84) and step.next_frame.dtype == torch.uint8
    if kind.adversarial:
        x = frames.float().div(127.5).sub(1).reshape(3, -1, 84, 84)
        predictions = generator(x, torch.randint(0, 6, (3, 2)))
        logits = MultiScaleDiscriminator(discriminator_cfg, generator_cfg)(x, torch.randint(0, 6, (3, 2)), predictions)
        assert [tuple(logit.shape) for logit in logits] == [(3,)] * len(predictions)


def test_config_for_is_the_presets_generator_for_multiscale_kinds():
    from dataclasses import replace

    for preset in PRESETS:
        assert model_kind("gan").config_for(preset, action_history=2, **SHAPE) == replace(
            PRESETS[preset].generator, action_history=2, **SHAPE)
    assert model_kind("oh").config_for("paper", action_history=1, **SHAPE).hidden == 2048  # Oh et al.'s
    assert model_kind("oh").config_for("cpu", action_history=1, **SHAPE).hidden == 1024


def test_an_unknown_kind_is_a_one_line_usage_error(tmp_path):
    with pytest.raises(UsageError) as error:
        model_kind("vae")
    assert str(error.value) == "unknown model kind 'vae'; choose one of 'gan', 'mathieu', 'l2', 'oh'"
    with pytest.raises(UsageError, match="unknown model kind 'vae'"):
        resolve_config(TrainModelConfig(data=tmp_path, out=tmp_path / "run", model="vae", preset="tiny"))
    state = torch.load(SHIPPED / "pong" / "l2.pt", weights_only=False)
    state["model"]["kind"] = "vae"
    torch.save(state, tmp_path / "vae.pt")
    with pytest.raises(CheckpointError) as error:
        load_dynamics(tmp_path / "vae.pt")
    assert "unknown kind 'vae'" in str(error.value) and "\n" not in str(error.value)


@pytest.mark.parametrize("path", sorted(p for p in SHIPPED.glob("*/*.pt") if p.stem != "dqn"),
                         ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_the_shipped_models_load_unchanged(path):
    """Each shipped dynamics checkpoint builds its stored kind and config, with exactly its weights."""
    state = torch.load(path, map_location="cpu", weights_only=False)
    dynamics = load_dynamics(path, bf16=False, device="cpu")
    kind = model_kind(state["model"]["kind"])
    assert dynamics.name == state["model"]["kind"]
    assert isinstance(dynamics.cfg, kind.config_class())
    assert dynamics.cfg == kind.config_class()(**state["model"]["generator"])
    loaded = dynamics.generator.state_dict()
    assert loaded.keys() == state["generator"].keys()
    assert all(torch.equal(loaded[k], state["generator"][k]) for k in loaded)
    frames = torch.randint(0, 256, (2, dynamics.history, *dynamics.frame_shape), dtype=torch.uint8)
    step = dynamics.step(frames, torch.zeros(2, max(dynamics.action_history, 1), dtype=torch.int64))
    assert step.next_frame.shape == (2, *dynamics.frame_shape)
    assert Path(path).parent.name == dynamics.game


def test_a_new_kind_is_one_module_and_one_registry_line(breakout_dataset, tmp_path, monkeypatch):
    """tests/kind_example.py plus one MODEL_KINDS entry: train-model trains it, load_dynamics loads it."""
    from gantree.models.kinds import ModelKind
    from gantree.training.dynamics import train_model

    monkeypatch.setitem(MODEL_KINDS, "oneconv", ModelKind("tests.kind_example", "OneConvConfig", "one convolution",
                                                         adversarial=False, takes_actions=True))
    summary = train_model(TrainModelConfig(data=breakout_dataset, out=tmp_path / "run", model="oneconv", preset="tiny",
                                           iterations=3, eval_every=3, eval_windows=8, progress=False))
    assert summary["iterations"] == 3 and summary["model"] == "oneconv"
    dynamics = load_dynamics(tmp_path / "run" / "model.pt", bf16=False, device="cpu")
    assert dynamics.name == "oneconv" and type(dynamics.generator).__name__ == "OneConv"
    assert dynamics.cfg.action_history == 2 and dynamics.cfg.kernel_size == 3
    step = dynamics.step(torch.zeros(2, 4, 84, 84, dtype=torch.uint8), torch.zeros(2, 2, dtype=torch.int64))
    assert step.next_frame.shape == (2, 84, 84)
