import re
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import gantree
from gantree import games
from gantree.envs import PROTOCOLS, action_meanings, env_settings, gym_id, make_env, resolve_game
from gantree.errors import UsageError


@pytest.mark.parametrize(
    "protocol,frame_size,grayscale,shape",
    [
        ("paper", 84, True, (84, 84)),
        ("machado", 84, True, (84, 84)),
        ("paper", (105, 80), True, (105, 80)),
        ("paper", 64, False, (3, 64, 64)),
        ("machado", "full", False, (3, 210, 160)),
        ("paper", None, True, (210, 160)),
    ],
)
def test_observation_shapes_and_values(protocol, frame_size, grayscale, shape):
    env = make_env("pong", protocol=protocol, frame_size=frame_size, grayscale=grayscale)
    observation, info = env.reset(seed=1)
    assert observation.shape == shape and observation.dtype == np.uint8
    assert env.observation_space.contains(observation)
    frames = [observation]
    for step in range(60):
        observation, reward, terminated, truncated, info = env.step(step % env.action_space.n)
        assert observation.shape == shape and observation.dtype == np.uint8
        assert isinstance(reward, float) and not terminated and not truncated
        frames.append(observation)
    frames = np.stack(frames)
    # Real Pong frames: a coloured field (not black), and the picture changes over time.
    assert frames.mean() > 40
    assert (np.abs(np.diff(frames.astype(int), axis=0)).sum(axis=tuple(range(1, frames.ndim))) > 0).mean() > 0.5
    assert info["episode_frame_number"] == 60 * PROTOCOLS[protocol].frameskip


def test_observation_is_max_of_last_two_raw_frames():
    env = make_env("pong", frame_size="full")
    env.reset(seed=0)
    for _ in range(30):
        observation, *_ = env.step(2)
    # Re-run the last agent step by hand at frameskip 1 from a snapshot and max-pool its frames.
    state = env.clone_state()
    observation, *_ = env.step(3)
    env.restore_state(state)
    ale = env._ale
    raw = []
    for _ in range(4):
        ale.act(env._actions[3])
        raw.append(ale.getScreenGrayscale())
    np.testing.assert_array_equal(observation, np.maximum(raw[-1], raw[-2]))


def test_game_names_resolve():
    for name in ["pong", "Pong", "ALE/Pong-v5", "PongNoFrameskip-v4", "PongDeterministic-v4"]:
        assert resolve_game(name) == "pong"
    assert resolve_game("MsPacman") == "ms_pacman"
    assert resolve_game("ALE/BeamRider-v5") == "beam_rider"
    assert resolve_game("ms_pacman") == "ms_pacman"
    assert len(gantree.all_games()) > 50
    assert action_meanings("pong") == ("NOOP", "FIRE", "RIGHT", "LEFT", "RIGHTFIRE", "LEFTFIRE")
    assert len(action_meanings("pong", full_action_space=True)) == 18


def _check_recorded_action_sets(names):
    recorded = games._recorded()
    assert recorded is not None, "game_actions.json is not the installed ale-py's: python -m gantree.games --write"
    for game in names:
        assert games._loaded_minimal_actions(game) == tuple(recorded["games"][game]), game


def test_recorded_games_are_what_ale_py_ships():
    """game_actions.json names the same games as the installed ale-py, the same ones unloadable
    (ale-py's isSupportedROM, no ROM loaded), and the recorded action sets of a spread of games
    are what the emulator reports (all of them: the slow test below)."""
    assert (games.all_games(), games.unsupported_games()) == games._probed()
    assert {"combat", "joust", "maze_craze", "warlords"} & set(games.unsupported_games())
    _check_recorded_action_sets(["pong", "breakout", *games.all_games()[::12]])


@pytest.mark.slow
def test_recorded_action_sets_of_every_game_are_the_emulators():
    _check_recorded_action_sets(games.all_games())


def test_an_unloadable_rom_is_a_usage_error_not_an_abort():
    with pytest.raises(UsageError, match="ships its ROM but its emulator cannot load it"):
        make_env("combat")
    with pytest.raises(UsageError, match="cannot load"):
        resolve_game("ALE/Warlords-v5")


def test_an_env_checks_its_action_set_against_the_settings():
    from dataclasses import replace

    from gantree.envs import AtariEnv, env_settings
    from gantree.errors import GantreeError

    with pytest.raises(GantreeError, match="emulator's actions"):
        AtariEnv(replace(env_settings("pong"), action_meanings=action_meanings("breakout")))


@pytest.mark.parametrize("protocol", ["paper", "machado"])
def test_gymnasium_env_checker_passes(protocol):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(make_env("pong", protocol=protocol, noop_max=30))
    problems = [str(w.message) for w in caught if "having a spec" not in str(w.message)]
    assert not problems, problems


def test_gymnasium_make_with_registered_ids_passes_the_checker_in_every_render_mode():
    assert gym_id("ms_pacman") == "gantree/MsPacman-v0" and gym_id("ALE/Pong-v5") == "gantree/Pong-v0"
    assert {gym_id(game) for game in gantree.all_games()} <= set(gym.registry)
    env = gym.make("gantree/Breakout-v0", protocol="machado", frame_size=64)
    assert env.unwrapped.settings == make_env("breakout", protocol="machado", frame_size=64).settings
    assert env.unwrapped.metadata["render_fps"] == 15
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)  # with a spec: also remakes the env in rgb_array and human mode
    assert not [str(w.message) for w in caught], [str(w.message) for w in caught]
    # The same frames as make_env under the same seed and actions, through gymnasium's wrappers.
    direct = make_env("breakout", protocol="machado", frame_size=64)
    (observation, info), (direct_observation, direct_info) = env.reset(seed=5), direct.reset(seed=5)
    np.testing.assert_array_equal(observation, direct_observation)
    assert info == direct_info
    for step in range(50):
        np.testing.assert_array_equal(env.step(step % 4)[0], direct.step(step % 4)[0])


def test_render_modes():
    env = make_env("pong", render_mode="rgb_array")
    env.reset(seed=0)
    screen = env.render()
    assert screen.shape == (210, 160, 3) and screen.dtype == np.uint8 and screen.mean() > 40
    human = make_env("pong", render_mode="human")
    human.reset(seed=0)
    assert human.render() is None
    np.testing.assert_array_equal(human.step(2)[0], env.step(2)[0])  # a window changes nothing it plays
    with pytest.raises(UsageError, match="render_mode 'ansi'"):
        make_env("pong", render_mode="ansi")


def test_gymnasium_id_with_the_module_prefix_needs_no_import():
    code = "import gymnasium; env = gymnasium.make('gantree.envs:gantree/Pong-v0'); print(env.reset(seed=0)[0].shape)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0 and result.stdout.strip() == "(84, 84)", result.stderr


def test_unknown_game_names_closest():
    with pytest.raises(UsageError, match=r"unknown game 'pongg'; closest: pong"):
        make_env("pongg")


@pytest.mark.parametrize("bad,needle", [
    (dict(protocol="v5"), "unknown protocol 'v5'"), (dict(frame_size=4), "frame size 4x4 is out of range"),
    (dict(frame_size=(300, 80)), "frame size 300x80 is out of range"), (dict(frame_size="big"), "'big': use N, HxW"),
    (dict(noop_max=-1), "noop_max must be an integer in 0..1000, got -1")])
def test_bad_env_options(bad, needle):
    with pytest.raises(UsageError, match=re.escape(needle)):
        make_env("pong", **bad)


@pytest.mark.parametrize("protocol", ["paper", "machado"])
def test_clone_restore_replays_byte_identical(protocol):
    env = make_env("breakout", protocol=protocol, noop_max=30)
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    for action in rng.integers(0, env.action_space.n, 40):
        env.step(int(action))
    state = env.clone_state()
    actions = rng.integers(0, env.action_space.n, 200)

    def replay():
        out = []
        for action in actions:
            observation, reward, terminated, truncated, info = env.step(int(action))
            out.append((observation.copy(), reward, terminated, info["lives"]))
            if terminated:
                break
        return out

    first = replay()
    for detour in range(3):  # the env's last applied action differs after each detour
        env.restore_state(state)
        for _ in range(5):
            env.step(detour % env.action_space.n)
        env.restore_state(state)
        second = replay()
        assert len(first) == len(second)
        for a, b in zip(first, second):
            np.testing.assert_array_equal(a[0], b[0])
            assert a[1:] == b[1:]


def test_seeded_resets_are_reproducible_and_sticky_actions_differ():
    def run(seed, protocol):
        env = make_env("breakout", protocol=protocol)
        env.reset(seed=seed)
        return np.stack([env.step(i % 4)[0] for i in range(150)])

    np.testing.assert_array_equal(run(5, "machado"), run(5, "machado"))
    assert not np.array_equal(run(5, "machado"), run(6, "machado"))  # sticky actions follow the seed
    np.testing.assert_array_equal(run(5, "paper"), run(6, "paper"))  # the paper protocol is deterministic


@pytest.mark.parametrize("grayscale", [True, False])
def test_render_after_restore_shows_the_restored_screen(grayscale):
    """ALE snapshots hold no screen: render() after restore_state shows the restored state's, in this env
    and in another one (as the planner's oracle restores into its twin)."""
    env = make_env("pong", grayscale=grayscale)
    env.reset(seed=0)
    for _ in range(60):
        env.step(2)
    screen, state = env.render(), env.clone_state()
    for _ in range(30):
        env.step(3)
    assert not np.array_equal(env.render(), screen)  # the game moved on
    env.restore_state(state)
    np.testing.assert_array_equal(env.render(), screen)
    twin = make_env("pong", grayscale=grayscale)
    twin.reset(seed=1)
    twin.restore_state(state)
    np.testing.assert_array_equal(twin.render(), screen)
    for player in (env, twin):  # and play on from there alike, render() following the emulator again
        player.step(3)
    np.testing.assert_array_equal(env.render(), twin.render())
    np.testing.assert_array_equal(env.render(), env._ale.getScreenRGB())
    assert not np.array_equal(env.render(), screen)


def test_render_after_restoring_a_serialized_state():
    """The snapshots a DQN run saves to resume (env_state) keep the screen; one saved without it restores
    all the rest."""
    from gantree.training.dqn import env_state, restore_env_state

    env = make_env("pong")
    env.reset(seed=0)
    for _ in range(60):
        env.step(2)
    screen, saved = env.render(), env_state(env)
    after = [env.step(0)[0] for _ in range(3)]
    restore_env_state(env, saved)
    np.testing.assert_array_equal(env.render(), screen)
    for _ in range(30):
        env.step(3)
    restore_env_state(env, {**saved, "raw": saved["raw"][:2]})  # no RGB screen in it
    np.testing.assert_array_equal(env.observation, saved["observation"].numpy())
    np.testing.assert_array_equal(np.stack([env.step(0)[0] for _ in range(3)]), np.stack(after))


def test_numpy_integer_seeds_and_bad_seeds():
    """A numpy integer seeds as the same Python integer does; a bad seed is gantree's one-line UsageError,
    checked before Gymnasium's reset sees it."""
    def run(env, seed):
        env.reset(seed=seed)
        return np.stack([env.step(i % 4)[0] for i in range(60)])

    made, plain = make_env("breakout", protocol="machado", seed=np.int64(5)), make_env("breakout", protocol="machado")
    np.testing.assert_array_equal(made.observation, plain.reset(seed=5)[0])
    np.testing.assert_array_equal(run(made, np.int64(7)), run(plain, 7))
    np.testing.assert_array_equal(run(made, np.uint32(7)), run(plain, 7))
    for bad, needle in ((-1, "got -1"), (1.5, "got 1.5 (float)"), (True, "got True")):
        with pytest.raises(UsageError, match=f"^seed must be a non-negative integer, {re.escape(needle)}") as error:
            made.reset(seed=bad)
        assert "\n" not in str(error.value)
    with pytest.raises(UsageError, match="seed must be a non-negative integer, got -1"):
        make_env("pong", seed=np.int64(-1))


def test_time_limit_truncates():
    from dataclasses import replace

    from gantree.envs import AtariEnv, env_settings

    env = AtariEnv(replace(env_settings("pong"), max_episode_steps=10))
    env.reset(seed=0)
    flags = [env.step(0)[2:4] for _ in range(10)]
    assert flags[-1] == (False, True) and all(f == (False, False) for f in flags[:-1])


def test_raw_screens_are_what_the_observation_pools():
    import cv2

    env = make_env("ms_pacman", frame_size=None)  # full size: the observation is the maximum itself
    with pytest.raises(RuntimeError, match="reset"):
        env.raw_screens()
    env.reset(seed=0)
    for action in np.random.default_rng(0).integers(0, 9, 30):
        observation, *_ = env.step(int(action))
    screens = env.raw_screens()
    assert screens.shape == (2, 210, 160) and screens.dtype == np.uint8
    np.testing.assert_array_equal(observation, screens.max(axis=0))
    # Ms. Pac-Man's ghosts flicker: the two screens differ, and an 84x84 frame is their maximum resized.
    assert (screens[0] != screens[1]).any()
    small = make_env("ms_pacman")
    small.reset(seed=0)
    for action in np.random.default_rng(0).integers(0, 9, 30):
        observation, *_ = small.step(int(action))
    np.testing.assert_array_equal(observation, cv2.resize(screens.max(axis=0), (84, 84), interpolation=cv2.INTER_AREA))


def _free_paddle_state(env):
    """Step Pong with NOOP until its paddle can move (RIGHT and NOOP lead apart)."""
    for _ in range(400):
        if not env.same_outcome(2, 0):
            return
        env.step(0)
    raise AssertionError("the paddle never moved")


@pytest.mark.parametrize("protocol", ["paper", "machado"])
def test_twin_actions_have_the_same_outcome_and_leave_the_env_as_it_was(protocol):
    env = make_env("pong", protocol=protocol)
    env.reset(seed=5)
    _free_paddle_state(env)
    state = env.clone_state()
    # Pong: NOOP, FIRE, RIGHT, LEFT, RIGHTFIRE, LEFTFIRE; FIRE does nothing (the serve is automatic).
    assert env.same_outcome(0, 1) and env.same_outcome(2, 4) and env.same_outcome(3, 5)
    assert not env.same_outcome(0, 2) and not env.same_outcome(2, 3) and not env.same_outcome(1, 4)
    after = [env.step(a)[0].copy() for a in (2, 2, 3)]
    env.restore_state(state)
    np.testing.assert_array_equal(np.stack(after), np.stack([env.step(a)[0] for a in (2, 2, 3)]))
    breakout = make_env("breakout", protocol=protocol)
    breakout.reset(seed=5)
    for _ in range(5):
        breakout.step(0)
    assert not breakout.same_outcome(1, 0)  # FIRE serves the ball


@pytest.mark.parametrize("bad", [(84,), 84.0, (84, 84.5), True, "84x", [84, 84, 3]])
def test_env_options_from_python_are_one_line_errors(bad):
    """What gym.make or env_settings get from Python is checked as the command line's: a UsageError naming it."""
    with pytest.raises(UsageError, match="frame.size"):
        env_settings("pong", frame_size=bad)
    with pytest.raises(UsageError, match="noop_max must be an integer in 0..1000, got '3'"):
        env_settings("pong", noop_max="3")
    assert env_settings("pong", frame_size="105x80").frame_shape == (105, 80)
    assert env_settings("pong", frame_size=(np.int64(84), 84)).frame_shape == (84, 84)


@pytest.mark.parametrize("action,message", [
    (6, "action 6 is out of range 0..5"),
    (-1, "action -1 is out of range 0..5"),
    (1.0, "action must be an integer in 0..5, got 1.0 (float)"),
    (True, "action must be an integer in 0..5, got True (bool)"),
    (np.bool_(True), "action must be an integer in 0..5, got np.True_ (bool)"),
    (np.array(True), "action must be an integer in 0..5, got array(True) (ndarray)"),
    ("1", "action must be an integer in 0..5, got '1' (str)"),
])
def test_step_refuses_actions_that_are_not_an_index(action, message):
    """An action is an index into the game's action set: a float, a truth value or a string is refused with one
    line, and the env still steps afterwards (integers of numpy and torch are indexes)."""
    import torch

    env = make_env("pong")
    env.reset(seed=0)
    with pytest.raises(UsageError, match=f"^{message.replace('(', '[(]').replace(')', '[)]')}$"):
        env.step(action)
    with pytest.raises(UsageError, match="action must be an integer in 0..5, got tensor[(]True[)] [(]Tensor[)]"):
        env.step(torch.tensor(True))
    for ok in (np.int64(2), torch.tensor(3), 0):
        observation, *_ = env.step(ok)
        assert observation.shape == (84, 84)
