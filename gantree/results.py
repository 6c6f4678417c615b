"""What the evaluation files of ``gantree evaluate`` name, read the same whatever version of gantree wrote
them. Imports neither torch nor the planners, so the report can use it."""

from __future__ import annotations

from typing import Any


def planner_and_model(result: dict[str, Any]) -> tuple[str, str]:
    """(planner, model) of an evaluation result as :func:`gantree.playing.summarise_games` writes it, or as older files did:
    the model's name under ``planner`` and the planner's under ``search``, or (before MCTS) no planner key:
    the tree wherever a model was named."""
    named = str(result.get("planner", "none"))
    if "model" in result:
        return named, str(result["model"])
    if "search" in result:
        return str(result["search"]), named
    return ("none" if named == "none" else "tree"), named
