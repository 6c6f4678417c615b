"""What the package declares: every module gantree imports is a declared dependency."""

import ast
import re
import sys
import tomllib
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def imported_top_level_modules(folder: Path) -> set[str]:
    modules = set()
    for path in folder.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                modules |= {alias.name.split(".")[0] for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                modules.add(node.module.split(".")[0])
    return modules - set(sys.stdlib_module_names) - {"gantree", "__future__"}


def requirement_names(requirements: list[str]) -> set[str]:
    return {re.split(r"[<>=!~\[; ]", r, maxsplit=1)[0].lower().replace("_", "-") for r in requirements}


def test_every_module_gantree_imports_is_a_declared_dependency():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    declared = requirement_names(project["dependencies"])
    distributions = metadata.packages_distributions()
    undeclared = {}
    for module in sorted(imported_top_level_modules(ROOT / "gantree")):
        names = {name.lower().replace("_", "-") for name in distributions.get(module, [module])}
        if not names & declared:
            undeclared[module] = sorted(names)
    assert not undeclared, f"imported by gantree but not in pyproject's dependencies: {undeclared}"
    assert "rliable" not in declared and "pandas" not in declared  # one trimmed mean needs scipy only


def test_the_shipped_models_are_package_data_and_load_by_name_from_anywhere(tmp_path, monkeypatch):
    """Every file under gantree/pretrained is in the wheel's package data, and the shipped names resolve
    whatever the working directory; an unknown name is refused with the names there are."""
    import fnmatch

    import pytest

    import gantree
    from gantree.checkpoints import CheckpointError
    from gantree.shipped import SHIPPED, shipped_models

    patterns = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["gantree"]
    files = [path.relative_to(SHIPPED.parent).as_posix() for path in SHIPPED.rglob("*") if path.is_file()]
    assert len(files) >= 10
    assert [f for f in files if not any(fnmatch.fnmatch(f, p) for p in patterns)] == []
    assert {"pong/dqn", "pong/gan", "breakout/dqn", "breakout/planning"} <= set(shipped_models())
    monkeypatch.chdir(tmp_path)
    agent = gantree.load_agent("breakout", planner="tree", dynamics="breakout/planning")
    assert agent.settings.game == "breakout" and agent.planner.settings()["blend"] == 0.7
    assert gantree.load_dynamics("pong/gan").game == "pong"
    with pytest.raises(CheckpointError, match="tetris: no such checkpoint, nor a shipped agent .*pong/dqn"):
        gantree.load_agent("tetris")


def test_a_shipped_name_a_run_folder_and_a_path_digest_the_file_they_load(tmp_path, monkeypatch):
    """Every command matches a model by the digest of the file it loads: a shipped name, a run folder
    (its model.pt) and the file's path give one digest; an unknown name is refused in one line."""
    import shutil

    import pytest

    from gantree.checkpoints import CheckpointError
    from gantree.files import file_digest
    from gantree.shipped import SHIPPED, model_file, model_file_digest

    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(SHIPPED / "pong" / "gan.pt", run / "model.pt")
    monkeypatch.chdir(tmp_path)
    assert model_file("pong", "agent") == SHIPPED / "pong" / "dqn.pt"
    assert model_file(run, "dynamics") == run / "model.pt"
    digest = file_digest(SHIPPED / "pong" / "gan.pt")
    assert model_file_digest("pong/gan", "dynamics") == model_file_digest(run, "dynamics") == digest
    with pytest.raises(CheckpointError, match="^pong/nothing: no such checkpoint, nor a shipped dynamics"):
        model_file_digest("pong/nothing", "dynamics")
