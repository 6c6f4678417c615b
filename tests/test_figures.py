"""The prediction figures (Figure 3, Figure 4, rollout GIF) and open-loop rollouts, on real ALE frames."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from gantree.data.episodes import open_dataset
from gantree.models.dynamics import CopyLastDynamics, open_loop_rollout
from gantree.models.learned import load_dynamics
from gantree.report import figures
from gantree.training.dynamics import TrainModelConfig, train_model

from .conftest import make_dataset


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Eight short random Breakout episodes (84x84 gray, 4 actions), one of them in the test split."""
    return make_dataset(tmp_path_factory.mktemp("figures") / "data", steps=1500)


def train_tiny(data, out, model):
    train_model(TrainModelConfig(data=data, out=out, model=model, preset="tiny", iterations=20, eval_every=10,
                                 eval_windows=32, progress=False))
    return out / "model.pt"


@pytest.fixture(scope="module")
def gan(data, tmp_path_factory):
    """A tiny action-conditional GAN (history 4, action history 2); barely trained, but a real checkpoint."""
    return train_tiny(data, tmp_path_factory.mktemp("gan"), "gan")


@pytest.fixture(scope="module")
def mathieu(data, tmp_path_factory):
    """A tiny Mathieu net: the same generator without action planes (action history 0)."""
    return train_tiny(data, tmp_path_factory.mktemp("mathieu"), "mathieu")


def lively(path):
    """The tiny GAN with random last layers: a few iterations leave it exactly copy-last (its last layers start
    at zero), and a model that predicts change and depends on actions makes the tests below mean something."""
    dynamics = load_dynamics(path)
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for net in dynamics.generator.nets:
            net[-1].weight.copy_(0.05 * torch.randn(net[-1].weight.shape, generator=generator))
    return dynamics


@pytest.fixture(scope="module")
def episode(data):
    dataset = open_dataset(data)
    return dataset.episode(max(range(len(dataset)), key=lambda e: dataset.episode_lengths[e]))


def png_size(path):
    with Image.open(path) as image:
        assert image.format == "PNG"
        image.verify()
        return image.size


def expected_png_size(rows, cols):
    width, height = figures._figure_inches(rows, cols, (84, 84))
    return round(width * figures.DPI), round(height * figures.DPI)


# --- rollouts -------------------------------------------------------------------------------------
def test_copy_last_rollout_repeats_the_start_frame(episode):
    predicted, true = figures.rollout(CopyLastDynamics(), episode.frames, episode.actions, start=10, steps=7)
    assert predicted.dtype == np.uint8 and predicted.shape == (7, 84, 84)
    np.testing.assert_array_equal(predicted, np.repeat(episode.frames[10][None], 7, axis=0))
    np.testing.assert_array_equal(true, episode.frames[11:18])


def test_rollout_feeds_the_model_its_own_predictions(gan, episode):
    dynamics = lively(gan)
    t = 20
    predicted, _ = figures.rollout(dynamics, episode.frames, episode.actions, start=t, steps=3)
    assert (predicted[0] != episode.frames[t]).any()
    step = dynamics.step(torch.from_numpy(episode.frames[t - 3:t + 1][None]),
                         torch.from_numpy(episode.actions[t - 1:t + 1][None])).next_frame[0]
    np.testing.assert_array_equal(predicted[0], step.numpy())  # step 1: the true history
    second = dynamics.step(torch.from_numpy(np.concatenate([episode.frames[t - 2:t + 1], predicted[:1]])[None]),
                           torch.from_numpy(episode.actions[t:t + 2][None])).next_frame[0]
    np.testing.assert_array_equal(predicted[1], second.numpy())  # step 2: the prediction joins the history


def test_open_loop_rollout_matches_single_rollouts_and_the_windows_time_convention(gan, data):
    dynamics, steps = lively(gan), 5
    dataset = open_dataset(data)
    windows = dataset.windows("train", history=4, action_history=2, horizon=steps)
    picks = [0, 37, 150]
    batch = windows.batch(picks)
    actions = torch.cat([batch["actions"], batch["future_actions"]], dim=1)
    predicted = open_loop_rollout(dynamics, batch["frames"], actions, steps)
    assert predicted.dtype == torch.uint8 and predicted.shape == (3, steps, 84, 84)
    # The same windows found in their episodes: rollout's truth is the windows' next frames, its predictions
    # those of the batch.
    bounds = np.cumsum([0] + [dataset.episode_lengths[e] + 1 for e in windows.episodes])
    for row, pick in enumerate(picks):
        position = windows.positions[pick]
        k = int(np.searchsorted(bounds, position, side="right")) - 1
        episode = dataset.episode(windows.episodes[k])
        single, true = figures.rollout(dynamics, episode.frames, episode.actions, int(position - bounds[k]), steps)
        np.testing.assert_array_equal(true, batch["next_frames"][row].numpy())
        np.testing.assert_array_equal(single, predicted[row].numpy())


def test_rollout_without_action_history_and_its_bounds(mathieu, episode):
    dynamics = load_dynamics(mathieu)
    assert dynamics.action_history == 0
    predicted, true = figures.rollout(dynamics, episode.frames, episode.actions, start=3, steps=4)
    assert predicted.shape == true.shape == (4, 84, 84)
    with pytest.raises(ValueError, match="start"):
        figures.rollout(dynamics, episode.frames, episode.actions, start=2, steps=4)  # needs 3 earlier frames
    with pytest.raises(ValueError, match="start"):
        figures.rollout(dynamics, episode.frames, episode.actions, start=episode.steps - 3, steps=4)
    with pytest.raises(ValueError, match="steps"):
        open_loop_rollout(dynamics, torch.zeros(1, 4, 84, 84, dtype=torch.uint8), torch.zeros(1, 0), 0)


# --- figures --------------------------------------------------------------------------------------
def test_figure_scales_shows_every_scale(gan, episode, tmp_path):
    dynamics = load_dynamics(gan)
    t = 30
    path = figures.figure_scales(dynamics, episode.frames[t - 3:t + 1], episode.actions[:t + 1], tmp_path / "f3.png",
                                 true_next=episode.frames[t + 1], action_meanings=["NOOP", "FIRE", "RIGHT", "LEFT"])
    assert path == tmp_path / "f3.png"
    assert png_size(path) == expected_png_size(2, 4)  # 4 inputs; 2 scales and the truth
    copy = figures.figure_scales(CopyLastDynamics(), episode.frames[:t + 1], [], tmp_path / "copy.png",
                                 true_next=episode.frames[t + 1])
    assert png_size(copy) == expected_png_size(2, 4)  # 1 input; the one prediction and the truth (min. width)


@pytest.mark.parametrize("model", ["mathieu", "copy"])
def test_figure_actions_is_flat_for_models_without_actions(model, mathieu, episode, tmp_path):
    dynamics = CopyLastDynamics() if model == "copy" else load_dynamics(mathieu)
    meanings = ["NOOP", "FIRE", "RIGHT", "LEFT"]
    t = 40
    result = figures.figure_actions(dynamics, episode.frames[:t + 1], episode.actions[:t], tmp_path / "f4.png",
                                    meanings, true_next=episode.frames[t + 1], true_action=int(episode.actions[t]))
    assert result.differences == dict.fromkeys(meanings, 0.0)
    assert png_size(result.png) == expected_png_size(2, 5)  # x_t / truth, then one column per action
    saved = json.loads(result.json.read_text())
    assert result.json == tmp_path / "f4.json"
    assert saved["mean_abs_difference_to_reference"] == result.differences and saved["reference_action"] == "NOOP"


def test_figure_actions_predicts_each_action_from_the_same_history(gan, episode, tmp_path):
    dynamics = lively(gan)
    meanings = ["NOOP", "FIRE", "RIGHT", "LEFT"]
    t = 40
    result = figures.figure_actions(dynamics, episode.frames[t - 3:t + 1], episode.actions[:t], tmp_path / "f4.png",
                                    meanings)
    history = torch.from_numpy(episode.frames[t - 3:t + 1][None])
    for a, meaning in enumerate(meanings):  # each number is against the NOOP prediction on [a_(t-1), a]
        prediction = dynamics.step(history, torch.tensor([[int(episode.actions[t - 1]), a]])).next_frame
        noop = dynamics.step(history, torch.tensor([[int(episode.actions[t - 1]), 0]])).next_frame
        expected = (prediction.int() - noop.int()).abs().float().mean().item()
        assert result.differences[meaning] == pytest.approx(expected, abs=1e-6)
    assert result.differences["NOOP"] == 0 and max(result.differences.values()) > 0


def test_figure_actions_rejects_bad_inputs(gan, episode, tmp_path):
    dynamics = load_dynamics(gan)
    meanings = ["NOOP", "FIRE", "RIGHT", "LEFT"]
    frames, actions = episode.frames[:10], episode.actions[:9]
    with pytest.raises(ValueError, match="history of 4"):
        figures.figure_actions(dynamics, frames[-3:], actions, tmp_path / "x.png", meanings)
    with pytest.raises(ValueError, match="uint8"):
        figures.figure_actions(dynamics, frames.astype(np.float32), actions, tmp_path / "x.png", meanings)
    with pytest.raises(ValueError, match="at least j - 1 = 1"):
        figures.figure_actions(dynamics, frames, [], tmp_path / "x.png", meanings)
    with pytest.raises(ValueError, match="integers"):
        figures.figure_actions(dynamics, frames, actions.astype(np.float32), tmp_path / "x.png", meanings)
    with pytest.raises(ValueError, match="3 actions, the model has 4"):
        figures.figure_actions(dynamics, frames, actions, tmp_path / "x.png", meanings[:3])
    with pytest.raises(ValueError, match="uint8"):
        figures.figure_scales(dynamics, frames.astype(np.int64), actions, tmp_path / "x.png")
    assert not list(tmp_path.iterdir())


def test_rollout_gif_frames_show_truth_prediction_and_difference(episode, tmp_path):
    path = figures.rollout_gif(CopyLastDynamics(), episode.frames, episode.actions, 5, 6, tmp_path / "r.gif", fps=5)
    zoom = math.ceil(figures.GIF_MIN_HEIGHT / 84)
    with Image.open(path) as gif:
        assert gif.format == "GIF" and gif.n_frames == 6 and gif.info["duration"] == 200
        assert gif.size == (3 * 84 * zoom + 2 * figures.GIF_GAP, figures.GIF_HEADER + 84 * zoom)
        for k in range(gif.n_frames):
            gif.seek(k)
            canvas = np.asarray(gif.convert("RGB")).astype(int)[figures.GIF_HEADER:]
            # Each panel back at frame size; labels are drawn over its top rows: compare below them.
            truth_panel, prediction_panel, heat_panel = (
                canvas[:, p * (84 * zoom + figures.GIF_GAP):][:, :84 * zoom][::zoom, ::zoom][10:] for p in range(3))
            truth, copied = episode.frames[5 + k + 1].astype(int)[10:], episode.frames[5].astype(int)[10:]
            differ = np.abs(truth - copied) > 40
            assert differ.any()  # the ball moved: the panels can tell truth from prediction
            assert np.abs(truth_panel[..., 0] - truth).mean() < 4 < np.abs(truth_panel[..., 0] - copied)[differ].mean()
            assert np.abs(prediction_panel[..., 0] - copied).mean() < 4  # copy-last: the start frame, every step
            brightness = heat_panel.sum(axis=-1)
            assert brightness[~differ & (truth == copied)].mean() < 30 < brightness[differ].mean()


def test_colour_frames(tmp_path):
    """Full-size RGB frames [C, H, W] (the paper's setting) go through every figure."""
    frames = np.random.default_rng(0).integers(0, 256, (12, 3, 210, 160), dtype=np.uint8)
    actions = np.arange(11) % 6
    copy, meanings = CopyLastDynamics(), [f"action {a}" for a in range(6)]
    assert png_size(figures.figure_scales(copy, frames[:5], actions[:5], tmp_path / "f3.png", true_next=frames[5]))
    result = figures.figure_actions(copy, frames[:5], actions[:4], tmp_path / "f4.png", meanings, true_next=frames[5])
    assert set(result.differences.values()) == {0.0}
    with Image.open(figures.rollout_gif(copy, frames, actions, 4, 3, tmp_path / "r.gif")) as gif:
        assert gif.n_frames == 3 and gif.size[1] == figures.GIF_HEADER + 210 * 2


def test_movement_start_picks_the_biggest_change():
    frames = np.zeros((6, 4, 4), np.uint8)
    frames[3, :2] = 255  # frames 2 -> 3 and 3 -> 4 both change 8 pixels: the earliest wins
    assert figures.movement_start(frames, 0, 4) == 2
    assert figures.movement_start(frames, 3, 4) == 3


def test_make_prediction_figures(gan, data, tmp_path):
    paths = figures.make_prediction_figures(gan, data, tmp_path / "figs", split="test", seed=0)
    assert set(paths) == {"figure3", "figure4", "figure4_json", "rollout"}
    assert all(Path(p).is_file() and Path(p).parent == tmp_path / "figs" for p in paths.values())
    assert png_size(paths["figure3"]) == expected_png_size(2, 4)
    assert png_size(paths["figure4"]) == expected_png_size(2, 5)
    assert set(json.loads(paths["figure4_json"].read_text())["mean_abs_difference_to_reference"]) == {
        "NOOP", "FIRE", "RIGHT", "LEFT"}
    with Image.open(paths["rollout"]) as gif:
        assert gif.format == "GIF" and 1 <= gif.n_frames <= 30


def test_the_figures_command_refuses_bad_input_and_keeps_earlier_figures(gan, data, tmp_path, capsys):
    """`gantree figures`: a bad split or --steps is one line and exit 2 with nothing written; a second run into
    the same --out is refused unless --overwrite; a writer already on --out is refused."""
    from gantree.cli import main
    from gantree.locks import writer_lock

    def run(*args):
        capsys.readouterr()
        try:
            code = main(["figures", "--checkpoint", str(gan), "--data", str(data), *map(str, args)])
        except SystemExit as stop:  # a parse error (tyro)
            code = stop.code
        return code, capsys.readouterr().err

    out = tmp_path / "figs"
    for args, needle in ((["--split", "bogus"], "bogus"), (["--steps", "0"], "--steps must be >= 1")):
        code, err = run("--out", out, *args)
        assert code == 2 and needle in err and "Traceback" not in err, err
        assert not out.exists()
    assert run("--out", out, "--steps", "3")[0] == 0
    made = {p.name: p.stat().st_mtime_ns for p in out.iterdir() if not p.name.startswith(".")}
    assert set(made) == {*figures.FIGURE_FILES, "figures.json"}
    code, err = run("--out", out, "--steps", "3")
    assert code == 2 and "already holds figure3.png" in err and "--overwrite" in err
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir() if not p.name.startswith(".")} == made
    with writer_lock(out, "another figures"):
        code, err = run("--out", out, "--steps", "3", "--overwrite")
    assert code == 1 and "being written by another gantree process" in err
    assert run("--out", out, "--steps", "3", "--overwrite")[0] == 0
    assert json.loads((out / "figures.json").read_text())["steps"] == 3


def test_a_model_without_actions_steps_on_none_and_one_with_actions_refuses_it(gan, mathieu, episode):
    from gantree.errors import UsageError

    history = torch.as_tensor(episode.frames[:4])[None]
    blind = load_dynamics(mathieu)
    assert torch.equal(blind.step(history, None).next_frame, blind.step(history, torch.zeros((1, 0), dtype=torch.int64)).next_frame)
    with pytest.raises(UsageError, match=r"actions must be int64 \[B, >=2\], got None"):
        load_dynamics(gan).step(history, None)


def test_figures_and_eval_model_refuse_a_model_of_another_game(gan, data, tmp_path):
    """A model is never drawn or scored on another game's frames: another game of the same action count (as
    Ms. Pac-Man and BeamRider, 9 each) is a one-line error, as another action count is."""
    from gantree.errors import UsageError
    from gantree.evaluation import _check_models_fit

    dynamics = load_dynamics(gan)
    dynamics.game = "pong"
    with pytest.raises(UsageError, match="trained on pong, the dataset is breakout"):
        figures.make_prediction_figures(dynamics, data, tmp_path / "figs", steps=3)
    with pytest.raises(UsageError, match="trained on pong, the dataset is breakout"):
        _check_models_fit({"gan": dynamics}, open_dataset(data))
    assert not (tmp_path / "figs").exists()
    dynamics.game, dynamics.num_actions = "breakout", 6
    with pytest.raises(UsageError, match="has 6 actions, the dataset 4"):
        figures.make_prediction_figures(dynamics, data, tmp_path / "figs", steps=3)
