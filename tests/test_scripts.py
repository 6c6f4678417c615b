"""The measurement scripts of scripts/ on real frames."""

import importlib.util
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def load_script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_ghost_error_classes_and_errors_on_real_ms_pacman_frames():
    ghost_error = load_script("ghost_error")
    played = ghost_error.play(games=1, seed=900, max_steps=120)
    game = played[0]
    assert game["frames"].shape == (121, 84, 84) and game["masks"].shape == (121, 3, 84, 84)
    masks = game["masks"]
    # The classes are disjoint; ghosts and Ms. Pac-Man are small and present in most frames.
    assert not (masks[:, 0] & masks[:, 1]).any() and not (masks[:, 0] & masks[:, 2]).any()
    assert 0 < masks[:, 0].mean() < 0.05 and 0 < masks[:, 1].mean() < 0.02 and masks[:, 2].mean() > 0.7
    assert masks[:, 0].any(axis=(1, 2)).mean() > 0.9
    data = ghost_error.windows(played, count=30, horizon=3, seed=0)
    assert data["frames"].shape == (30, 4, 84, 84) and data["actions"].shape == (30, 4)
    assert data["truth"].shape == (30, 3, 84, 84) and data["masks"].shape == (30, 4, 3, 84, 84)
    classes = ghost_error.step_masks(data["masks"], 1)
    perfect = ghost_error.class_errors(data["truth"][:, 0], data["truth"][:, 0], classes)
    assert all(perfect[c]["mse"] == 0 for c in ghost_error.CLASSES)
    copy = ghost_error.class_errors(data["frames"][:, -1], data["truth"][:, 0], classes)
    # Copy-last errs where things move: far more per pixel on the ghosts than on the maze.
    assert copy["ghosts"]["mse"] > 20 * copy["rest"]["mse"]
    assert np.isclose(sum(copy[c]["error_share"] for c in ghost_error.CLASSES), 1.0, atol=0.05)  # score rows: rest


def test_ghost_error_action_effect_is_where_the_action_moves_the_prediction():
    from gantree.models.learned import load_dynamics

    ghost_error = load_script("ghost_error")
    data = ghost_error.windows(ghost_error.play(games=1, seed=901, max_steps=80), count=12, horizon=1, seed=0)
    shares = ghost_error.action_effect(load_dynamics("pretrained/ms_pacman/gan.pt"), data, batch=6)
    assert set(shares) == set(ghost_error.CLASSES) and 0.9 < sum(shares.values()) <= 1.0 + 1e-9
    # Per pixel the action changes the prediction most where Ms. Pac-Man is.
    classes = ghost_error.step_masks(data["masks"], 1).float().mean(dim=(0, 2, 3))
    density = {c: shares[c] / float(classes[i]) for i, c in enumerate(ghost_error.CLASSES)}
    assert density["ms_pacman"] > density["rest"]
