"""The layers of marl_sa (docs/architecture.md): each imports only the layers below it, and only the adapter
imports ``bluesky``. Read from the source with ``ast``, imports at the top of a module and inside functions alike."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "marl_sa"
SUBPACKAGES = ("core", "adapter", "envs", "rl", "deploy", "evaluation")
BASE = ("procs", "resources", "usage")  # leaf helpers of the standard library only, for any layer
ROOT = "root"  # marl_sa/__init__.py: the version, nothing else

# Which layers each layer may import (its own included). "top": the command line, demo, benchmarks and the
# ``python -m`` entry points, which may import anything.
ALLOWED = {
    "core": {"core", ROOT},
    "adapter": {"adapter", "core", "base", ROOT},
    "envs": {"envs", "core", "adapter", "base", ROOT},
    "rl": {"rl", "core", "envs", "base", ROOT},
    "deploy": {"deploy", "core", "adapter", "rl", "base", ROOT},
    "evaluation": {"evaluation", "core", "adapter", "envs", "rl", "deploy", "scenarios", "base", ROOT},
    "scenarios": {"core", "base", ROOT},
    "plots": {"core", "base", ROOT},
    "base": set(),
}
# The arrows that go the other way, each inside the one function that needs it (docs/architecture.md).
LAZY_EXCEPTIONS = {
    ("marl_sa.envs.env", "marl_sa.plots"),  # SeparationEnv.render draws with the episode pictures
    ("marl_sa.plots", "marl_sa.rl.policy"),  # the picture of a training run's configuration
    ("marl_sa.plots", "marl_sa.rl.ppo"),
    ("marl_sa.plots", "marl_sa.rl.policy_file"),  # its "from RUN" label names a run as the rl layer does
}
THIRD_PARTY = {"core": {"numpy"}}  # beyond the standard library


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def layer_of(module: str) -> str:
    parts = module.split(".")
    if len(parts) == 1:
        return ROOT
    if parts[1] in SUBPACKAGES:
        return parts[1]
    if parts[1] in BASE:
        return "base"
    if parts[1] in ("scenarios", "plots"):
        return parts[1]
    return "top"


def imports_of(path: Path) -> list[tuple[str, bool]]:
    """(imported module, lazy) for every import of the file; ``from marl_sa.core import geo`` is marl_sa.core.geo."""
    tree = ast.parse(path.read_text(), str(path))
    top_level = set(map(id, tree.body))
    found = []
    for node in ast.walk(tree):
        lazy = id(node) not in top_level
        if isinstance(node, ast.Import):
            found += [(alias.name, lazy) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{path}: relative import (marl_sa uses absolute ones)"
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                found.append((sub if sub in MODULES else node.module, lazy))
    return found


@pytest.mark.parametrize("module", sorted(MODULES))
def test_each_layer_imports_only_the_layers_below_it(module):
    layer = layer_of(module)
    if layer == "top":
        return
    wrong = []
    for target, lazy in imports_of(MODULES[module]):
        if not (target == "marl_sa" or target.startswith("marl_sa.")):
            continue
        if (module, target) in LAZY_EXCEPTIONS:
            assert lazy, f"{module} imports {target} at its top: only inside the function that needs it"
            continue
        if layer_of(target) not in ALLOWED[layer]:
            wrong.append(f"{target} ({layer_of(target)})")
    assert not wrong, f"{module} ({layer}) imports {', '.join(wrong)}"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_only_the_adapter_imports_bluesky(module):
    touching = [t for t, _ in imports_of(MODULES[module]) if t == "bluesky" or t.startswith("bluesky.")]
    assert not touching or module == "marl_sa.adapter.sim", f"{module} imports {touching}"


def test_the_core_needs_numpy_only():
    for module in (m for m in MODULES if layer_of(m) == "core"):
        third = {t.split(".")[0] for t, _ in imports_of(MODULES[module])} - {"marl_sa", "__future__"}
        third -= set(sys.stdlib_module_names)
        assert third <= THIRD_PARTY["core"], f"{module} imports {sorted(third)}"


def test_the_fast_backend_imports_neither_env_nor_vector():
    # They are its peers: what they share with it is in marl_sa.envs.types.
    targets = {t for t, _ in imports_of(MODULES["marl_sa.envs.fastsim"])}
    assert not targets & {"marl_sa.envs.env", "marl_sa.envs.vector"}, targets


def test_every_module_is_in_a_known_place():
    # A new module is placed in a layer (or is one of the top-level tools): an unplaced name fails here.
    top = {"marl_sa.cli", "marl_sa.demo", "marl_sa.bench", "marl_sa.train", "marl_sa.evaluate",
           "marl_sa.verify", "marl_sa.checkpoint"}
    unplaced = sorted(m for m in MODULES if layer_of(m) == "top" and m not in top)
    assert not unplaced, unplaced


@pytest.mark.parametrize("shim", ["train", "evaluate", "verify", "checkpoint"])
def test_entry_point_shims_carry_no_code(shim):
    tree = ast.parse(MODULES[f"marl_sa.{shim}"].read_text())
    body = [n for n in tree.body if not (isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant))]
    assert len(body) == 2 and isinstance(body[0], ast.ImportFrom) and isinstance(body[1], ast.If), shim


def test_the_library_imports_no_ray():
    """Ray is an optional extra: the modules that use it import it only when asked to run on it. In the fast
    suite's venv, which has no Ray, this also checks that they import at all."""
    from .conftest import REPO, run_script

    modules = ["marl_sa.evaluation.cli", "marl_sa.rl.train", "marl_sa.evaluation.ray", "marl_sa.envs.ray"]
    result = run_script("loaded_modules", cwd=REPO, args={"modules": modules, "watch": ["ray"]}, timeout_s=120)
    assert result["main"]["loaded"] == []
