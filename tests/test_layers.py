"""The packages form layers: a module imports only from its own layer or the ones below it (docs/development.md)."""

import ast
from pathlib import Path

from tests.conftest import REPO

LAYERS = {
    "ppdac_core.maths": 0,
    "ppdac_core.config": 1,
    "ppdac_core.algos": 2,
    "envs": 2,
    "ppdac_core.records": 3,
    "ppdac_core.running": 4,
    "ppdac_cli": 5,
}
"""From the bottom: the learning maths, configuration, algorithms and environments, records, running experiments, the CLI."""


def layer(module: str) -> str | None:
    """The layer a dotted module name belongs to (None for a module outside the project).

    An algorithm's settings (`ppdac_core/algos/NAME_settings.py`) are configuration, as is the torch-free
    package that holds them: they sit beside the learner they describe, a layer below it.
    """
    if module == "ppdac_core.algos" or (module.startswith("ppdac_core.algos.") and module.endswith("_settings")):
        return "ppdac_core.config"
    return next((name for name in LAYERS if module == name or module.startswith(f"{name}.")), None)


def modules_imported(source: str) -> set[str]:
    """Every module `source` imports, at the top or inside a function (deferred imports count too); a name
    imported from the `ppdac_core` package itself counts as its subpackage."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names |= {f"{node.module}.{alias.name}" for alias in node.names} if node.module == "ppdac_core" else {node.module}
    return names


def imported(source: str) -> set[str]:
    """Every project module `source` imports."""
    return {name for name in modules_imported(source) if layer(name)}


def upward(sources: dict[str, str]) -> list[str]:
    """Each import of a module from a layer above its own, as 'importer (layer) imports target (layer)'."""
    return [
        f"{name} ({layer(name)}) imports {target} ({layer(target)})"
        for name, source in sources.items() if layer(name)
        for target in sorted(imported(source))
        if LAYERS[layer(target)] > LAYERS[layer(name)]
    ]


def modules() -> dict[str, Path]:
    found = {}
    for folder in ("ppdac_core", "envs", "ppdac_cli"):
        for path in sorted((REPO / folder).rglob("*.py")):
            parts = path.relative_to(REPO).with_suffix("").parts
            found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def test_every_module_lives_in_a_layer() -> None:
    assert [name for name in modules() if layer(name) is None] == ["ppdac_core"]


def test_no_import_goes_up_a_layer() -> None:
    assert upward({name: path.read_text() for name, path in modules().items()}) == []


def test_an_upward_import_is_found_however_it_is_written() -> None:
    """The check itself: a maths module reaching for the database, at the top or deferred, is reported."""
    sources = {
        "ppdac_core.maths.nets": "def f():\n    from ppdac_core.records.storage import Database\n",
        "ppdac_core.config.x": "from ppdac_core import running\nimport ppdac_cli.main\nfrom ppdac_core.maths import rng\n",
        "envs.coin": "from ppdac_core.algos import base\n",
    }
    assert upward(sources) == [
        "ppdac_core.maths.nets (ppdac_core.maths) imports ppdac_core.records.storage (ppdac_core.records)",
        "ppdac_core.config.x (ppdac_core.config) imports ppdac_cli.main (ppdac_cli)",
        "ppdac_core.config.x (ppdac_core.config) imports ppdac_core.running (ppdac_core.running)",
    ]


def sql_imports(source: str) -> set[str]:
    """The SQLAlchemy modules `source` imports, other than its exceptions (which the CLI turns into one-line errors)."""
    return {name for name in modules_imported(source) if name.split(".")[0] == "sqlalchemy" and name != "sqlalchemy.exc"}


def test_only_the_records_layer_writes_queries() -> None:
    """Running experiments and the CLI ask the run repository; SQL lives in one layer."""
    outside = {name: sorted(sql_imports(path.read_text())) for name, path in modules().items()
               if layer(name) != "ppdac_core.records"}
    assert {name: found for name, found in outside.items() if found} == {}
    assert sql_imports("from sqlalchemy import select\nimport sqlalchemy.exc") == {"sqlalchemy"}
