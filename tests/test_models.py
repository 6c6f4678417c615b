"""The multi-scale generator and discriminator (eq. 1, 2), their training loop and checkpoints."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from gantree.errors import UsageError
from gantree.models.learned import load_dynamics
from gantree.models.multiscale import (
    DiscriminatorConfig,
    GeneratorConfig,
    MultiScaleDiscriminator,
    MultiScaleGenerator,
    frame_pyramid,
    targets_at_scales,
)
from gantree.training.checkpoint import CheckpointError
from gantree.training.dynamics import Trainer, TrainModelConfig, train_model


def small_generator(**overrides):
    cfg = GeneratorConfig(scales=(4, 2, 1), feature_maps=((8,), (8,), (8,)), kernel_sizes=((3, 3),) * 3, **overrides)
    return MultiScaleGenerator(cfg)


@pytest.mark.parametrize("height,width,channels,scales", [(84, 84, 1, (4, 2, 1)), (32, 32, 3, (8, 4, 2, 1)),
                                                          (210, 160, 3, (8, 4, 2, 1))])
def test_eq1_shapes_at_every_scale(height, width, channels, scales):
    n = len(scales)
    cfg = GeneratorConfig(frame_height=height, frame_width=width, channels=channels, scales=scales,
                          feature_maps=((4,),) * n, kernel_sizes=((3, 3),) * n)
    generator = MultiScaleGenerator(cfg)
    frames = torch.rand(2, 4 * channels, height, width) * 2 - 1
    predictions = generator(frames, torch.tensor([[0, 1], [2, 3]]))
    assert [tuple(p.shape) for p in predictions] == [(2, channels, round(height / f), round(width / f)) for f in scales]
    discriminator = MultiScaleDiscriminator(DiscriminatorConfig(feature_maps=((4,),) * n, kernel_sizes=((3,),) * n,
                                                                fully_connected=((8,),) * n), cfg)
    logits = discriminator(frames, torch.tensor([[0, 1], [2, 3]]), predictions)
    assert [tuple(l.shape) for l in logits] == [(2,)] * n


def test_untrained_change_generator_is_copy_last():
    generator = small_generator()
    frames = torch.rand(3, 4, 84, 84) * 2 - 1
    prediction = generator(frames, torch.zeros(3, 2, dtype=torch.int64))[-1]
    torch.testing.assert_close(prediction, frames[:, -1:])


def test_gradients_reach_every_scale_and_the_action_planes():
    generator = small_generator(predict_change=False)  # tanh variant: no zero-initialised last layers
    frames = torch.rand(4, 4, 84, 84) * 2 - 1
    actions = torch.tensor([[0, 1], [2, 3], [4, 5], [1, 1]])
    target = torch.rand(4, 1, 84, 84) * 2 - 1
    predictions = generator(frames, actions)
    sum(((p - t) ** 2).mean() for p, t in zip(predictions, targets_at_scales(target, generator.sizes))).backward()
    for k, net in enumerate(generator.nets):
        first = net[0].weight.grad
        guess = 1 if k > 0 else 0
        action_channels = first[:, 4 + guess :]
        assert action_channels.shape[1] == 12  # j * A = 2 * 6 one-hot planes
        assert first[:, :4].abs().sum() > 0, f"scale {k}: no gradient to the frames"
        assert action_channels.abs().sum() > 0, f"scale {k}: no gradient to the action planes"
    # Only the actions' planes differ between these two inputs: the output must differ too.
    with torch.no_grad():
        a = generator(frames[:1], actions[:1])[-1]
        b = generator(frames[:1], actions[2:3])[-1]
    assert (a - b).abs().max() > 0


def test_bad_generator_configs():
    with pytest.raises(ValueError, match="decrease to 1"):
        GeneratorConfig(scales=(1, 2))
    with pytest.raises(ValueError, match="too small"):
        GeneratorConfig(frame_height=16, frame_width=16, scales=(8, 1), feature_maps=((4,),) * 2,
                        kernel_sizes=((3, 3),) * 2)
    with pytest.raises(ValueError, match="odd"):
        GeneratorConfig(feature_maps=((4,),) * 3, kernel_sizes=((3, 4),) * 3)


def tiny_config(data, out, **overrides):
    return TrainModelConfig(data=Path(data), out=Path(out), preset="tiny", progress=False,
                            **{"eval_every": 10, "eval_windows": 64, **overrides})


def test_tiny_gan_overfits_a_tiny_dataset(breakout_dataset, tmp_path):
    """A tiny GAN on 8 fixed Breakout windows: the L2 loss falls and it beats copy-last there."""
    from gantree.metrics import frame_metrics, summarise
    from gantree.training.dynamics import prepare, to_uint8_like

    trainer = Trainer(tiny_config(breakout_dataset, tmp_path / "run", gdl_weight=0.0))
    fixed = trainer.train_windows.sample(8, np.random.default_rng(0), movement=True, movement_threshold=10.0)
    trainer.train_windows.sample = lambda *args, **kwargs: fixed
    first = trainer.train_step()
    for _ in range(600):  # 300 passed with 2 threads but not with 1 (+0.16 dB): fp sums differ by thread count
        logs = trainer.train_step()
    assert logs["loss/l2"] < 0.8 * first["loss/l2"]
    assert "loss/discriminator" in logs and "loss/adversarial" in logs
    frames, actions = prepare(fixed, "cpu")
    with torch.no_grad():
        predicted = to_uint8_like(trainer.generator(frames, actions)[-1], fixed["next_frame"])
    last = fixed["frames"][:, -1]
    model = summarise(frame_metrics(predicted, fixed["next_frame"], last))
    copy_last = summarise(frame_metrics(last, fixed["next_frame"], last))
    assert model["psnr"] > copy_last["psnr"] + 0.5
    assert model["psnr_changed"] > copy_last["psnr_changed"] + 0.3


def test_train_export_and_load(breakout_dataset, tmp_path):
    summary = train_model(tiny_config(breakout_dataset, tmp_path / "run", iterations=20))
    assert summary["iterations"] == 20 and "val/psnr" in summary and "val/psnr_changed_copy_last" in summary
    assert summary["seconds_this_run"] > 0
    import json

    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in records if "val/psnr" in r] == [10, 20]
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(tmp_path / "run" / "tensorboard"), size_guidance={"images": 0})
    events.Reload()
    images = events.Images("rollout/real_above_predicted")  # at each evaluation: 8 real frames above 8 predicted
    assert [image.step for image in images] == [10, 20] and (images[0].width, images[0].height) == (8 * 84, 2 * 84)
    dynamics = load_dynamics(tmp_path / "run" / "model.pt")
    assert dynamics.name == "gan" and dynamics.history == 4 and dynamics.action_history == 2
    frames = torch.zeros(5, 4, 84, 84, dtype=torch.uint8)
    step = dynamics.step(frames, torch.zeros(5, 2, dtype=torch.int64))
    assert step.next_frame.shape == (5, 84, 84) and step.next_frame.dtype == torch.uint8
    with pytest.raises(ValueError, match="frames must be uint8"):
        dynamics.step(frames[:, :3], torch.zeros(5, 2, dtype=torch.int64))
    with pytest.raises(ValueError, match="actions must be in"):
        dynamics.step(frames, torch.full((5, 2), 9))


def test_rollout_image_shows_real_frames_above_open_loop_predictions(breakout_dataset, tmp_path):
    trainer = Trainer(tiny_config(breakout_dataset, tmp_path / "run"))
    image = trainer.rollout_image(agent_steps=5)
    episode = trainer.dataset.episode(trainer.dataset.episode_indices("val")[0])
    assert image.shape == (2 * 84, 5 * 84) and image.dtype == np.uint8
    assert np.array_equal(image[:84], np.concatenate(list(episode.frames[4:9]), axis=-1))  # after history 4
    # The untrained change generator copies the last frame: its predictions are the last real frame, held.
    assert np.abs(image[84:, 4 * 84:].astype(int) - episode.frames[3]).max() <= 2
    assert trainer.generator.training  # back in training mode


def test_exact_resume(breakout_dataset, tmp_path, monkeypatch):
    train_model(tiny_config(breakout_dataset, tmp_path / "straight", iterations=20))
    train_model(tiny_config(breakout_dataset, tmp_path / "split", iterations=10))
    steps, step = [], Trainer.step
    monkeypatch.setattr(Trainer, "step", lambda self, run: steps.append(1) or step(self, run))
    train_model(tiny_config(breakout_dataset, tmp_path / "split", iterations=20, resume=True))
    monkeypatch.undo()
    assert len(steps) == 10  # resumed from its checkpoint at 10, not trained again from the seed
    a = torch.load(tmp_path / "straight" / "model.pt", weights_only=True)["generator"]
    b = torch.load(tmp_path / "split" / "model.pt", weights_only=True)["generator"]
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
    with pytest.raises(UsageError, match="already holds a run"):
        train_model(tiny_config(breakout_dataset, tmp_path / "split", iterations=30))
    # Stopped after its last checkpoint but before exporting: resuming exports the same model.
    (tmp_path / "split" / "model.pt").unlink()
    (tmp_path / "split" / "summary.json").unlink()
    assert train_model(tiny_config(breakout_dataset, tmp_path / "split", iterations=20, resume=True))["iterations"] == 20
    c = torch.load(tmp_path / "split" / "model.pt", weights_only=True)["generator"]
    assert all(torch.equal(a[k], c[k]) for k in a)
    with pytest.raises(UsageError, match="options differ"):
        train_model(tiny_config(breakout_dataset, tmp_path / "split", iterations=30, resume=True, seed=1))
    # A loss weight or learning rate changed on resume would train another run under the same name.
    with pytest.raises(UsageError, match=r"options differ from the run's \(lr_generator, gdl_weight\)"):
        train_model(tiny_config(breakout_dataset, tmp_path / "split", iterations=30, resume=True, gdl_weight=0.5,
                                lr_generator=2e-3))


def test_a_checkpoint_keeps_the_losses_a_divergence_is_judged_against(breakout_dataset, tmp_path):
    trainer = Trainer(tiny_config(breakout_dataset, tmp_path / "a", iterations=5))
    for _ in range(3):
        trainer.recent_l2.append(trainer.train_step()["loss/l2"])
    resumed = Trainer(tiny_config(breakout_dataset, tmp_path / "b", iterations=5))
    resumed.load_state(trainer.state())
    assert resumed.recent_l2 == trainer.recent_l2 and len(resumed.recent_l2) == 3


def test_resume_refuses_a_dataset_grown_since(tmp_path):
    import shutil

    from .conftest import make_dataset

    data = make_dataset(tmp_path / "data", steps=600)
    train_model(tiny_config(data, tmp_path / "run", iterations=10))
    files = sorted((data / "episodes").glob("*.npz"))
    shutil.copy(files[0], files[0].with_name(f"{len(files):0{len(files[0].stem)}d}.npz"))  # as collect --resume adds
    with pytest.raises(UsageError, match=f"now holds {len(files) + 1} episodes, the run trained on {len(files)}"):
        train_model(tiny_config(data, tmp_path / "run", iterations=20, resume=True))


def test_a_resumed_run_keeps_the_precision_it_began_with(breakout_dataset, tmp_path):
    """--bf16 given when the run began, left out on resume: the run goes on in bf16 (the preset's default, here
    fp32, would change its arithmetic half way)."""
    train_model(tiny_config(breakout_dataset, tmp_path / "run", iterations=2, bf16=True))
    train_model(tiny_config(breakout_dataset, tmp_path / "run", iterations=4, resume=True))
    assert json.loads((tmp_path / "run" / "config.json").read_text())["bf16"] is True


def test_two_seeded_runs_are_identical(breakout_dataset, tmp_path):
    """One seed, the same weights; another seed, other weights (the seed is used)."""
    for name, seed in (("a", 0), ("b", 0), ("c", 1)):
        train_model(tiny_config(breakout_dataset, tmp_path / name, iterations=5, model="l2", seed=seed))
    a, b, c = (torch.load(tmp_path / name / "model.pt", weights_only=True)["generator"] for name in "abc")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a)


def test_corrupt_and_mismatched_checkpoints(breakout_dataset, tmp_path):
    train_model(tiny_config(breakout_dataset, tmp_path / "run", iterations=2))
    model = tmp_path / "run" / "model.pt"
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(model.read_bytes()[:300])
    with pytest.raises(CheckpointError, match="truncated"):
        load_dynamics(truncated)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_dynamics(tmp_path / "missing.pt")
    state = torch.load(model, weights_only=True)
    state["generator"] = {k: v[..., :1] for k, v in state["generator"].items()}
    torch.save(state, tmp_path / "mismatched.pt")
    with pytest.raises(CheckpointError, match="mismatched"):
        load_dynamics(tmp_path / "mismatched.pt")
    state["kind"] = "agent"
    torch.save(state, tmp_path / "agent.pt")
    with pytest.raises(CheckpointError, match="an agent checkpoint, expected a dynamics one"):
        load_dynamics(tmp_path / "agent.pt")


def test_divergence_rolls_back_then_stops(breakout_dataset, tmp_path, monkeypatch):
    from gantree.errors import GantreeError

    calls = {"n": 0}
    original = Trainer.train_step

    def poisoned(self):
        logs = original(self)
        calls["n"] += 1
        if calls["n"] > 3:
            logs["loss/generator"] = float("nan")
        return logs

    monkeypatch.setattr(Trainer, "train_step", poisoned)
    with pytest.raises(GantreeError, match="diverged"):
        train_model(tiny_config(breakout_dataset, tmp_path / "run", iterations=50))


def test_each_rollback_halves_the_rates_again_and_its_records_are_made_once(breakout_dataset, tmp_path,
                                                                             monkeypatch):
    """Three divergences after the checkpoint at iteration 40: each retry starts from it with the rates halved
    once more (1/2, 1/4, 1/8: never the same run replayed), and metrics.jsonl holds each iteration once."""
    calls, rates, moments = {"n": 0}, [], []
    original = Trainer.train_step

    def poisoned(self):
        calls["n"] += 1
        if calls["n"] in (57, 58, 59):  # the retries after the first rollback (and the first after the third)
            rates.append(self.g_optimizer.param_groups[0]["lr"])
            state = self.g_optimizer.state_dict()["state"]
            moments.append({k: v["exp_avg"].clone() for k, v in state.items()})
        logs = original(self)
        if calls["n"] in (56, 57, 58):  # iteration 56, then twice iteration 41 (retried from the checkpoint at 40)
            logs["loss/generator"] = float("nan")
        return logs

    monkeypatch.setattr(Trainer, "train_step", poisoned)
    cfg = tiny_config(breakout_dataset, tmp_path / "run", iterations=60, eval_every=40)
    summary = train_model(cfg)
    base = Trainer(tiny_config(breakout_dataset, tmp_path / "fresh", iterations=1)).g_optimizer.param_groups[0]["lr"]
    assert rates == pytest.approx([base / 2, base / 4, base / 8])
    # Every retry starts from the checkpoint's Adam moments, not from those a retry left behind.
    assert all(torch.equal(moments[0][k], later[k]) for later in moments[1:] for k in moments[0])
    assert summary["rollbacks"] == 3 and summary["iterations"] == 60
    iterations = [json.loads(line)["iteration"] for line in (tmp_path / "run" / "metrics.jsonl").open()]
    assert len(iterations) == len(set(iterations)) and 50 in iterations, iterations


def test_bad_training_options(breakout_dataset, tmp_path):
    for bad, message in [(dict(iterations=0), "--iterations"), (dict(action_history=0), "mathieu"),
                         (dict(crop=500), "larger than the frames"), (dict(horizon=0), "--horizon"),
                         (dict(crop=0), r"--crop 0 leaves the coarsest scale"),
                         (dict(crop=7), r"--crop 7 leaves the coarsest scale \(1/2\) under 4 pixels a side: use --crop 8")]:
        with pytest.raises(UsageError, match=message):
            train_model(tiny_config(breakout_dataset, tmp_path / "bad", **bad))
    assert not (tmp_path / "bad").exists()


def test_oh_model_trains_and_loads(breakout_dataset, tmp_path):
    summary = train_model(tiny_config(breakout_dataset, tmp_path / "oh", iterations=10, model="oh"))
    assert summary["model"] == "oh" and "val/psnr" in summary
    dynamics = load_dynamics(tmp_path / "oh" / "model.pt")
    assert dynamics.name == "oh" and dynamics.history == 4
    step = dynamics.step(torch.zeros(3, 4, 84, 84, dtype=torch.uint8), torch.zeros(3, 2, dtype=torch.int64))
    assert step.next_frame.shape == (3, 84, 84)
    with pytest.raises(UsageError, match="--crop does not work"):
        train_model(tiny_config(breakout_dataset, tmp_path / "oh2", model="oh", crop=32))


def test_data_parallel_with_two_cpu_processes(breakout_dataset, tmp_path):
    """torchrun --nproc_per_node 2 (gloo): trains data-parallel; rank 0 writes the run."""
    import json
    import os
    import subprocess
    import sys

    out = tmp_path / "ddp"
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29517",
               "-m", "gantree.cli", "train-model", "--data", str(breakout_dataset), "--out", str(out),
               "--preset", "tiny", "--iterations", "6", "--eval-every", "3", "--eval-windows", "16", "--no-progress"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run(command, capture_output=True, text=True, env=env, timeout=300)
    # the ranks' own errors come before torchrun's summary of them
    errors = [line for line in result.stderr.splitlines() if "rror" in line or "what()" in line or "terminate" in line]
    assert result.returncode == 0, "\n".join(errors[:20]) + "\n" + result.stderr[-1500:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["iterations"] == 6
    assert json.loads((out / "config.json").read_text())["world_size"] == 2
    assert load_dynamics(out / "model.pt").name == "gan"


@pytest.mark.slow
def test_shuffled_actions_lose_to_true_actions(tmp_path):
    """On Pong the agent's paddle moves with the action: a model trained with the actions of other
    windows (shuffled within each batch) predicts the paddle worse on held-out windows than the
    same model trained with the true actions (measured at 1,000 iterations: MSE 11.9 vs 19.9)."""
    from gantree.data.collect import CollectOptions, RandomPolicy, collect
    from gantree.envs import env_settings
    from gantree.training.dynamics import prepare, to_uint8_like

    settings = env_settings("pong", frame_size=42)
    data = tmp_path / "data"
    collect(settings, data, 2500, RandomPolicy(settings.num_actions), CollectOptions(seed=0, envs=1, progress=False))
    paddle = slice(35, 40)  # the agent's (right) paddle columns of a 42-wide Pong frame
    errors = {}
    for shuffle in (False, True):
        torch.manual_seed(0)
        trainer = Trainer(TrainModelConfig(data=data, out=tmp_path / f"run-{shuffle}", preset="tiny", model="l2",
                                           gdl_weight=0.0, progress=False))
        if shuffle:
            sample, permute = trainer.train_windows.sample, np.random.default_rng(1).permutation

            def shuffled(*args, sample=sample, permute=permute, **kwargs):
                batch = sample(*args, **kwargs)
                batch["actions"] = batch["actions"][torch.from_numpy(permute(len(batch["actions"])))]
                return batch

            trainer.train_windows.sample = shuffled
        for _ in range(800):
            trainer.train_step()
        windows = trainer.val_windows
        batch = windows.batch(np.arange(len(windows)))
        frames, actions = prepare(batch, "cpu")
        with torch.no_grad():
            predicted = to_uint8_like(trainer.generator(frames, actions)[-1], batch["next_frame"])
        errors[shuffle] = float(((predicted.float() - batch["next_frame"].float())[..., paddle] ** 2).mean())
    copy_last = float(((batch["frames"][:, -1].float() - batch["next_frame"].float())[..., paddle] ** 2).mean())
    assert errors[False] < 0.85 * errors[True] < 0.85 * copy_last, (errors, copy_last)


def test_init_from_starts_from_another_runs_weights(breakout_dataset, tmp_path):
    """--init-from: the generator (and discriminator from a run checkpoint) start as the other
    run's; a model of another kind or architecture is refused; counters start fresh."""
    train_model(tiny_config(breakout_dataset, tmp_path / "first", iterations=12))
    source = load_checkpoint_for_test(tmp_path / "first")
    trainer = Trainer(tiny_config(breakout_dataset, tmp_path / "second", iterations=5))
    message = trainer.init_from(tmp_path / "first")
    assert "generator and discriminator" in message
    for name, value in trainer.generator.state_dict().items():
        assert torch.equal(value, source["generator"][name]), name
    for name, value in trainer.discriminator.state_dict().items():
        assert torch.equal(value, source["discriminator"][name]), name
    assert trainer.iteration == 0
    fresh = Trainer(tiny_config(breakout_dataset, tmp_path / "third", iterations=5))
    assert fresh.init_from(tmp_path / "first" / "model.pt").startswith("generator from")
    summary = train_model(tiny_config(breakout_dataset, tmp_path / "fourth", iterations=5,
                                      init_from=tmp_path / "first"))
    assert summary["iterations"] == 5
    with pytest.raises(UsageError, match="a gan model, this run trains --model l2"):
        Trainer(tiny_config(breakout_dataset, tmp_path / "l2", model="l2")).init_from(tmp_path / "first")
    with pytest.raises(UsageError, match="generator differs"):
        Trainer(tiny_config(breakout_dataset, tmp_path / "h3", history=3)).init_from(tmp_path / "first")


def test_refine_maps_grows_a_trained_generator_from_its_exact_predictions(breakout_dataset, tmp_path):
    """--refine-maps: one more full-resolution scale; from --init-from a model of the preset's sizes the
    grown generator predicts exactly what that model does, then trains, resumes, exports and loads; it
    refuses kinds and presets it cannot grow, and a resume without it."""
    from gantree.training.dynamics import prepare

    train_model(tiny_config(breakout_dataset, tmp_path / "first", iterations=12))
    source = load_checkpoint_for_test(tmp_path / "first")
    grown = Trainer(tiny_config(breakout_dataset, tmp_path / "grown", iterations=14, refine_maps=(8, 8),
                                init_from=tmp_path / "first"))
    assert grown.generator_cfg.scales == (2, 1, 1) and grown.generator_cfg.feature_maps[-1] == (8, 8)
    assert len(grown.discriminator.convs) == 3
    assert "refine-maps scale starts at zero" in grown.init_from(tmp_path / "first")
    small = MultiScaleGenerator(GeneratorConfig(**source["model"]["generator"]))
    small.load_state_dict(source["generator"])
    batch = grown.val_windows.sample(6, np.random.default_rng(1), movement=False, movement_threshold=0.0)
    frames, actions = prepare(batch, "cpu")
    with torch.no_grad():
        assert torch.equal(grown.generator(frames, actions)[-1], small(frames, actions)[-1])
    summary = train_model(tiny_config(breakout_dataset, tmp_path / "grown", iterations=10, refine_maps=(8, 8),
                                      init_from=tmp_path / "first"))
    assert summary["iterations"] == 10
    last_weight = [name for name, _ in grown.generator.named_parameters() if name.startswith("nets.2.")][-2]
    assert grown.generator.state_dict()[last_weight].abs().sum() == 0  # (the trainer above was only initialised)
    trained = load_checkpoint_for_test(tmp_path / "grown")
    assert trained["generator"][last_weight].abs().sum() > 0  # the added scale has learned something
    resumed = train_model(tiny_config(breakout_dataset, tmp_path / "grown", iterations=14, refine_maps=(8, 8),
                                      resume=True))
    assert resumed["iterations"] == 14
    with pytest.raises(UsageError, match="options differ.*refine_maps"):
        train_model(tiny_config(breakout_dataset, tmp_path / "grown", iterations=16, resume=True))
    dynamics = load_dynamics(tmp_path / "grown" / "model.pt")
    step = dynamics.step(torch.zeros(2, 4, 84, 84, dtype=torch.uint8), torch.zeros(2, 2, dtype=torch.int64))
    assert step.next_frame.shape == (2, 84, 84)
    with pytest.raises(UsageError, match="--refine-maps needs a multi-scale generator"):
        Trainer(tiny_config(breakout_dataset, tmp_path / "oh", model="oh", refine_maps=(8,)))
    with pytest.raises(UsageError, match="predicts the change"):
        Trainer(TrainModelConfig(data=breakout_dataset, out=tmp_path / "paper", preset="paper", refine_maps=(8,)))
    with pytest.raises(UsageError, match="positive channel counts"):
        Trainer(tiny_config(breakout_dataset, tmp_path / "zero", refine_maps=(0,)))
    with pytest.raises(UsageError, match="generator differs"):  # a grown model cannot start an ungrown run
        Trainer(tiny_config(breakout_dataset, tmp_path / "back", iterations=5)).init_from(tmp_path / "grown")


def load_checkpoint_for_test(run):
    from gantree.training.checkpoint import latest_checkpoint, load_checkpoint

    return load_checkpoint(latest_checkpoint(run / "checkpoints"), kind="dynamics")


@pytest.mark.parametrize("bf16", [False, True])
def test_fused_conv_relu_matches_conv_then_relu(bf16, monkeypatch):
    """The generator and discriminator fuse each conv + ReLU into one oneDNN call on the CPU, take
    their first convolution's input as parts (input gradients only for the parts that need one) and
    pool before the ReLU: the same predictions, logits and gradients as the plain modules in order."""
    import gantree.models.fused_conv as kernel

    if bf16 and not kernel.bf16_convolution_supported():
        pytest.skip("this CPU has no oneDNN bf16 convolution (needs AVX512BW/VL/DQ or AVX-NE-CONVERT)")
    torch.manual_seed(0)
    cfg = GeneratorConfig(frame_height=32, frame_width=32, scales=(2, 1), feature_maps=((8, 16), (8, 16)),
                          kernel_sizes=((3, 3, 3), (5, 3, 3)), predict_change=False)
    generator = MultiScaleGenerator(cfg).to(memory_format=torch.channels_last)
    discriminator = MultiScaleDiscriminator(DiscriminatorConfig(feature_maps=((8,), (8, 8)), kernel_sizes=((3,), (3, 3)),
                                                                fully_connected=((16,), (16,)), pooled_size=2), cfg)
    frames = torch.rand(3, cfg.history, 32, 32) * 2 - 1
    actions = torch.randint(0, cfg.num_actions, (3, cfg.action_history))

    def run():
        generator.zero_grad()
        discriminator.zero_grad()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            predictions = generator(frames, actions)
            logits = discriminator(frames, actions, predictions)
        sum(logit.float().sum() for logit in logits).backward()
        grads = [p.grad.clone() for p in [*generator.parameters(), *discriminator.parameters()]]
        return [p.detach().float() for p in predictions + logits], grads

    calls = []
    apply = kernel._FusedConv.apply
    monkeypatch.setattr(kernel._FusedConv, "apply", lambda *args: calls.append(1) or apply(*args))
    fused_values, fused_grads = run()
    assert len(calls) == 2 + 2 + 1 + 2  # every conv followed by a ReLU (G: 2 per scale; D: one per conv)
    monkeypatch.setattr(kernel.ConvSequential, "forward", lambda self, x: torch.nn.Sequential.forward(
        self, kernel.concat_inputs(x) if isinstance(x, list) else x))
    plain_values, plain_grads = run()
    tolerance = dict(rtol=1e-2, atol=1e-3) if bf16 else dict(rtol=1e-5, atol=1e-6)
    for fused, plain in zip(fused_values + fused_grads, plain_values + plain_grads):
        torch.testing.assert_close(fused, plain, **tolerance)


@pytest.mark.parametrize("bf16", [False, True])
def test_a_frame_pyramid_made_once_gives_the_same_outputs(bf16):
    """The trainer makes the history's downscaled frames once for G and both D calls: the same
    predictions and logits as G and D downscaling the frames themselves."""
    torch.manual_seed(0)
    cfg = GeneratorConfig(frame_height=32, frame_width=32, scales=(4, 2, 1), feature_maps=((8,), (8,), (8,)),
                          kernel_sizes=((3, 3), (3, 3), (3, 3)))
    generator = MultiScaleGenerator(cfg)
    for net in generator.nets:  # predict_change starts the last layers at zero: make them act
        torch.nn.init.normal_(net[-1].weight, std=0.1)
    discriminator = MultiScaleDiscriminator(DiscriminatorConfig(feature_maps=((8,), (8,), (8,)), kernel_sizes=((3,),) * 3,
                                                                fully_connected=((8,),) * 3, pooled_size=2), cfg)
    frames = torch.rand(3, cfg.history, 32, 32) * 2 - 1
    actions = torch.randint(0, cfg.num_actions, (3, cfg.action_history))
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        pyramid = frame_pyramid(frames, generator.sizes)
        assert [level.shape[-1] for level in pyramid] == [8, 16, 32]
        own = generator(frames, actions)
        shared = generator(frames, actions, pyramid)
        logits_own = discriminator(frames, actions, own)
        logits_shared = discriminator(frames, actions, own, pyramid)
    for a, b in zip(own + logits_own, shared + logits_shared):
        assert torch.equal(a, b)


def test_adversarial_logits_freeze_the_discriminator_only_while_building_the_graph():
    """G's adversarial loss through a frozen D: G gets the same gradients, D gets none, and D's
    parameters train again afterwards."""
    from gantree.training.dynamics import adversarial_logits, bce

    torch.manual_seed(0)
    cfg = GeneratorConfig(frame_height=32, frame_width=32, scales=(2, 1), feature_maps=((8,), (8,)),
                          kernel_sizes=((3, 3), (3, 3)), predict_change=False)
    generator = MultiScaleGenerator(cfg)
    discriminator = MultiScaleDiscriminator(DiscriminatorConfig(feature_maps=((8,), (8,)), kernel_sizes=((3,), (3,)),
                                                                fully_connected=((8,), (8,)), pooled_size=2), cfg)
    frames = torch.rand(2, cfg.history, 32, 32) * 2 - 1
    actions = torch.randint(0, cfg.num_actions, (2, cfg.action_history))
    grads = []
    for logits_of in (lambda p: discriminator(frames, actions, p), lambda p: adversarial_logits(discriminator, frames, actions, p)):
        generator.zero_grad(set_to_none=True)
        discriminator.zero_grad(set_to_none=True)
        bce(logits_of(generator(frames, actions)), 1.0).backward()
        grads.append([p.grad.clone() for p in generator.parameters()])
        d_grads = [p.grad for p in discriminator.parameters()]
    assert all(g is None for g in d_grads)
    assert all(p.requires_grad for p in discriminator.parameters())
    for frozen, plain in zip(grads[1], grads[0]):
        torch.testing.assert_close(frozen, plain, rtol=0, atol=0)


def test_keep_large_allocations_is_set_once_and_changes_no_value(monkeypatch):
    """glibc's two thresholds are raised once (Linux: mallopt called twice, with glibc's parameters, then never
    again), and the generator's outputs are the same."""
    import sys

    from gantree import cpu_memory

    if not sys.platform.startswith("linux"):
        assert not cpu_memory.keep_large_allocations()
        return
    calls = []

    class FakeLibc:
        def mallopt(self, parameter, value):
            calls.append((parameter, value))
            return 1

    monkeypatch.setattr(cpu_memory, "_done", False)
    monkeypatch.setattr(cpu_memory.ctypes, "CDLL", lambda name: FakeLibc())
    assert cpu_memory.keep_large_allocations() and cpu_memory.keep_large_allocations()
    assert calls == [(-3, cpu_memory.MMAP_THRESHOLD_BYTES), (-1, cpu_memory.TRIM_BYTES)]  # M_MMAP_, M_TRIM_THRESHOLD
    monkeypatch.undo()
    torch.manual_seed(0)
    generator = MultiScaleGenerator(GeneratorConfig(frame_height=32, frame_width=32, scales=(2, 1),
                                                    feature_maps=((8,), (8,)), kernel_sizes=((3, 3),) * 2,
                                                    predict_change=False))
    frames, actions = torch.rand(2, 4, 32, 32) * 2 - 1, torch.randint(0, 6, (2, 2))
    with torch.no_grad():
        before = generator(frames, actions)[-1]
        assert cpu_memory.keep_large_allocations()  # the real glibc
        torch.testing.assert_close(generator(frames, actions)[-1], before, rtol=0, atol=0)


def test_sigterm_stops_training_at_a_checkpoint_and_resumes(breakout_dataset, tmp_path):
    """SIGTERM: train-model writes a checkpoint at the iteration it stopped, exits 130 and says how to
    resume; --resume then finishes the run."""
    import json
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "run"
    command = [sys.executable, "-m", "gantree.cli", "train-model", "--data", str(breakout_dataset), "--out", str(out),
               "--model", "gan", "--preset", "tiny", "--iterations", "100000", "--eval-every", "100000",
               "--checkpoint-minutes", "60", "--no-progress"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and not ((out / "metrics.jsonl").exists() and (out / "metrics.jsonl").read_text()):
        time.sleep(0.05)  # a record every 50 iterations
    process.send_signal(signal.SIGTERM)
    stdout, stderr = process.communicate(timeout=120)
    assert process.returncode == 130, stderr
    assert "stopped by SIGTERM at iteration" in stdout and "--resume" in stdout
    checkpoints = sorted((out / "checkpoints").glob("ckpt-*.pt"))
    assert len(checkpoints) == 1
    stopped_at = int(checkpoints[0].stem.split("-")[1])
    assert stopped_at >= 50 and f"iteration {stopped_at:,}" in stdout
    index = command.index("--iterations") + 1
    resumed = subprocess.run(command[:index] + [str(stopped_at + 10)] + command[index + 1:] + ["--resume"],
                             capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert json.loads((out / "summary.json").read_text())["iterations"] == stopped_at + 10


def test_paper_preset_trains_on_crops_and_predicts_full_frames(breakout_dataset, tmp_path):
    """The `paper` preset (Mathieu et al.'s sizes, 4 scales): trains on 32x32 crops, validates and
    predicts on full 84x84 frames (its generator is fully convolutional)."""
    summary = train_model(TrainModelConfig(data=Path(breakout_dataset), out=tmp_path / "paper", preset="paper",
                                           iterations=2, eval_every=2, eval_windows=4, progress=False))
    assert summary["iterations"] == 2 and math.isfinite(summary["val/psnr"])
    config = json.loads((tmp_path / "paper" / "config.json").read_text())
    assert config["crop"] == 32 and config["batch_size"] == 8
    dynamics = load_dynamics(tmp_path / "paper" / "model.pt")
    assert dynamics.name == "gan"
    step = dynamics.step(torch.zeros(2, 4, 84, 84, dtype=torch.uint8), torch.zeros(2, 2, dtype=torch.int64))
    assert step.next_frame.shape == (2, 84, 84) and step.next_frame.dtype == torch.uint8


def test_fast_preset_is_the_shipped_fast_gan_and_cheaper(pong_dataset, tmp_path):
    """`--preset fast` builds the generator of pretrained/pong/gan-fast.pt, which costs about a
    quarter of the cpu preset's per prediction, and trains like any other preset."""
    from dataclasses import replace

    from gantree.models.fused_conv import flop_counter
    from gantree.training.dynamics import PRESETS

    shipped = load_dynamics(Path(__file__).parents[1] / "pretrained" / "pong" / "gan-fast.pt")
    assert shipped.generator.cfg == replace(PRESETS["fast"].generator, num_actions=6)
    frames, actions = torch.zeros(1, 4, 84, 84), torch.zeros(1, 2, dtype=torch.int64)
    flops = {}
    for name in ("cpu", "fast"):
        counter = flop_counter()
        with counter, torch.no_grad():
            MultiScaleGenerator(replace(PRESETS[name].generator, num_actions=6))(frames, actions)
        flops[name] = counter.get_total_flops()
    assert 0.2 < flops["fast"] / flops["cpu"] < 0.3
    summary = train_model(TrainModelConfig(data=Path(pong_dataset), out=tmp_path / "fast", preset="fast",
                                           iterations=2, batch_size=4, eval_every=2, eval_windows=4, progress=False))
    assert summary["iterations"] == 2 and math.isfinite(summary["val/psnr"])


def test_status_lines_replace_the_bar_without_one(breakout_dataset, tmp_path, capsys, monkeypatch):
    from gantree.training import run as run_loop

    spec = run_loop.RunSpec(out=tmp_path, command="train-model", kind="dynamics", config=None, unit="iteration",
                            unit_name="iteration", total=2_000, description="train gan")
    now = [0.0]
    status = run_loop.StatusLines(spec, done=800, clock=lambda: now[0])
    now[0] = 60.0
    assert status.update(810) is None  # not yet 5 minutes
    now[0] = 300.0
    line = status.update(860, {"psnr": "38.10"})
    assert line == "train gan: iteration 860 of 2,000 (43.0%), 5 s per iteration, about 1 h 35 min left; psnr 38.10"
    assert capsys.readouterr().out == line + "\n"

    class EveryCall(run_loop.StatusLines):  # a clock that moves 10 minutes per reading
        def __init__(self, spec, done):
            ticks = iter(range(0, 10**6, 600))
            super().__init__(spec, done, clock=lambda: float(next(ticks)))

    monkeypatch.setattr(run_loop, "StatusLines", EveryCall)
    train_model(tiny_config(breakout_dataset, tmp_path / "run", iterations=3))
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("train gan: iteration")]
    assert [line.split(" of ")[0] for line in lines] == [f"train gan: iteration {i}" for i in (1, 2, 3)]
    assert "s/s" in lines[0] or "s per iteration" in lines[0]
    assert "psnr" not in lines[0] and "psnr" in lines[2]  # validated at its last iteration
    shown = lines[2].split("; ")[1]
    train_model(tiny_config(breakout_dataset, tmp_path / "run", iterations=5, resume=True))
    resumed = [line for line in capsys.readouterr().out.splitlines() if line.startswith("train gan: iteration")]
    assert resumed[0].startswith("train gan: iteration 4 of 5") and resumed[0].endswith("; " + shown)


def test_a_resumed_runs_log_holds_each_step_once_in_metrics_and_tensorboard(tmp_path):
    """Records written after the checkpoint a run resumes from are dropped: from metrics.jsonl (by the
    count the checkpoint kept) and from TensorBoard (its purge step), so each step shows one value."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from gantree.training import run as run_loop

    spec = run_loop.RunSpec(out=tmp_path, command="train-model", kind="dynamics", config=None, unit="iteration",
                            unit_name="iteration", total=6)
    first = run_loop.RunLog(tmp_path, spec, 0)
    for step in range(1, 6):
        first.log({"iteration": step, "loss": float(step)})
        if step == 3:
            kept = first.records  # what a checkpoint at iteration 3 stores
    first.close()
    assert kept == 3
    run_loop.keep_records(tmp_path / "metrics.jsonl", kept)  # what resuming from it does
    again = run_loop.RunLog(tmp_path, spec, 3, resumed=True)
    assert again.records == 3
    for step in (4, 5):
        again.log({"iteration": step, "loss": 10.0 * step})
    again.close()
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [(r["iteration"], r["loss"]) for r in records] == [(1, 1.0), (2, 2.0), (3, 3.0), (4, 40.0), (5, 50.0)]
    events = EventAccumulator(str(tmp_path / "tensorboard"))
    events.Reload()
    assert [(e.step, e.value) for e in events.Scalars("loss")] == [(1, 1.0), (2, 2.0), (3, 3.0), (4, 40.0), (5, 50.0)]
