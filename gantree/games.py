"""The game registry: the games ale-py ships, their names and action sets, without the emulator.

Two facts shape it. Loading a ROM costs 0.2-0.4 s (ALE resets the game as it loads), so naming the
actions of 100+ games by loading each would take half a minute. And ale-py 0.12 ships ROMs that
its own emulator cannot load (``combat``, ``joust``, ``maze_craze``, ``warlords``): loading one
aborts the process in C++ ("Attempt to wrap ROM ... failed"), which no ``try`` can catch.

So the registry reads ``game_actions.json``, the minimal action sets recorded from the ale-py
release it names (``python -m gantree.games --write`` records them again). With another ale-py
release installed, or ``ALE_ROMS_DIR`` set, it asks ale-py instead, loading a ROM only after
``ALEInterface.isSupportedROM`` has said the emulator knows it. Every env checks the action set
it loads against the registry's (:class:`gantree.envs.AtariEnv`), and tests/test_envs.py checks
the recorded table against the emulator.

This module imports neither numpy nor gymnasium, so ``gantree games`` starts fast.
"""

from __future__ import annotations

import difflib
import json
import os
import re
from functools import cache
from importlib import metadata
from pathlib import Path

from .errors import UsageError

ACTION_TABLE = Path(__file__).with_name("game_actions.json")

# ALE's 18 actions in action-index order: every game's full action set.
FULL_ACTION_SET = (
    "NOOP", "FIRE", "UP", "RIGHT", "LEFT", "DOWN", "UPRIGHT", "UPLEFT", "DOWNRIGHT", "DOWNLEFT",
    "UPFIRE", "RIGHTFIRE", "LEFTFIRE", "DOWNFIRE", "UPRIGHTFIRE", "UPLEFTFIRE", "DOWNRIGHTFIRE",
    "DOWNLEFTFIRE",
)


def import_ale():
    try:
        import ale_py
    except ImportError as error:  # pragma: no cover - ale-py is a hard dependency
        raise UsageError("ale-py is not installed: pip install 'ale-py>=0.9'") from error
    ale_py.ALEInterface.setLoggerMode(ale_py.LoggerMode.Error)  # before any construction: no banner
    return ale_py


def ale_version() -> str:
    return metadata.version("ale-py")


@cache
def _recorded() -> dict | None:
    """The recorded table, if it describes the installed ale-py and its own ROMs."""
    if os.environ.get("ALE_ROMS_DIR") or not ACTION_TABLE.exists():
        return None
    table = json.loads(ACTION_TABLE.read_text())
    return table if table["ale_py"] == ale_version() else None


@cache
def _probed() -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(loadable, unsupported) ROM ids, asking the installed ale-py (no ROM is loaded)."""
    ale_py = import_ale()
    from ale_py import roms

    loadable, unsupported = [], []
    for game in sorted(roms.get_all_rom_ids()):
        path = roms.get_rom_path(game)
        supported = path is not None and ale_py.ALEInterface.isSupportedROM(path) is not None
        (loadable if supported else unsupported).append(game)
    return tuple(loadable), tuple(unsupported)


def all_games() -> tuple[str, ...]:
    """Every game ale-py ships a ROM for and can load, as snake_case ids (``pong``, ``ms_pacman``)."""
    table = _recorded()
    return tuple(table["games"]) if table else _probed()[0]


def unsupported_games() -> tuple[str, ...]:
    """Games whose ROM ale-py ships but whose emulator cannot load it (loading would abort)."""
    table = _recorded()
    return tuple(table["unsupported"]) if table else _probed()[1]


def _normalise_name(name: str) -> str:
    text = name.strip()
    text = re.sub(r"^(ALE|gantree)/", "", text)
    text = re.sub(r"-v\d+$", "", text)
    text = re.sub(r"(NoFrameskip|Deterministic)$", "", text)
    # CamelCase -> snake_case ("MsPacman" -> "ms_pacman", "BeamRider" -> "beam_rider").
    text = re.sub(r"(?<=[a-z0-9])(?=[A-Z])", "_", text)
    return re.sub(r"[\s\-]+", "_", text).lower()


_ALIASES = {"mspacman": "ms_pacman", "beamrider": "beam_rider", "spaceinvaders": "space_invaders"}


def resolve_game(name: str) -> str:
    """Map ``pong``, ``Pong``, ``ALE/Pong-v5``, ``PongNoFrameskip-v4``, ``MsPacman`` ... to the ROM id.

    Raises ``UsageError`` naming the game and the closest known names, or saying that the
    installed ale-py cannot load its ROM.
    """
    if not isinstance(name, str):
        raise UsageError(f"game must be a name such as 'pong' or 'ALE/Pong-v5', got {name!r}")
    games = all_games()
    key = _normalise_name(name)
    key = _ALIASES.get(key.replace("_", ""), key)
    squashed = {g.replace("_", ""): g for g in (*games, *unsupported_games())}
    key = squashed.get(key.replace("_", ""), key)
    if key in games:
        return key
    if key in unsupported_games():
        raise UsageError(f"game {name!r}: ale-py {ale_version()} ships its ROM but its emulator cannot load it")
    close = difflib.get_close_matches(key, games, n=3, cutoff=0.6)
    hint = f"; closest: {', '.join(close)}" if close else "; `gantree games` lists them"
    raise UsageError(f"unknown game {name!r}{hint}")


def gym_name(game: str) -> str:
    """A game's PascalCase name in Gymnasium ids, as ale-py spells it (``ms_pacman`` -> ``MsPacman``)."""
    return game.title().replace("_", "")


def rom_path(game: str) -> Path:
    from ale_py import roms

    return Path(roms.get_rom_path(game))


def _loaded_minimal_actions(game: str) -> tuple[str, ...]:
    """The minimal action set the emulator reports after loading ``game`` (a loadable game)."""
    ale_py = import_ale()
    ale = ale_py.ALEInterface()
    ale.loadROM(rom_path(game))
    return tuple(action.name for action in ale.getMinimalActionSet())


@cache
def action_meanings(game: str, full_action_space: bool = False) -> tuple[str, ...]:
    """Names of the actions of ``game`` in action-index order (``NOOP``, ``FIRE``, ``RIGHT``...)."""
    game = resolve_game(game)
    if full_action_space:
        return FULL_ACTION_SET
    table = _recorded()
    if table:
        return tuple(table["games"][game])
    return _loaded_minimal_actions(game)


def record_table() -> dict:
    """The table ``game_actions.json`` holds, read from the installed ale-py (loads every loadable ROM)."""
    loadable, unsupported = _probed()
    return {
        "ale_py": ale_version(),
        "games": {game: list(_loaded_minimal_actions(game)) for game in loadable},
        "unsupported": list(unsupported),
    }


def _write_table() -> None:
    table = record_table()
    lines = [f'  "ale_py": {json.dumps(table["ale_py"])},', '  "games": {']
    lines += [f"    {json.dumps(game)}: {json.dumps(actions)}," for game, actions in table["games"].items()]
    lines[-1] = lines[-1].rstrip(",")
    lines += ["  },", f'  "unsupported": {json.dumps(table["unsupported"])}']
    ACTION_TABLE.write_text("{\n" + "\n".join(lines) + "\n}\n")
    print(f"{ACTION_TABLE}: {len(table['games'])} games, {len(table['unsupported'])} unsupported, "
          f"ale-py {table['ale_py']}")


if __name__ == "__main__":
    import sys

    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python -m gantree.games --write   (records game_actions.json from the installed ale-py)")
    _recorded.cache_clear()
    _write_table()
