"""The package layering the README promises, checked on every import statement (lazy ones included).

reducers/ is usable on its own; the simulator, controller and metrics know nothing of models; the
model knows nothing of training or of the simulator's loop (only its sensor contract,
tokenbench.sim.spec, and the instruction bank its tokenizer is trained on). Not checked here: the
packages above the model (agent, train, run, commands) may use both the model and the simulator
(training collects DAgger episodes through the agent; the agent is what drives the model).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# package -> what it may never import (prefix match on the imported module's dotted name)
FORBIDDEN = {
    "reducers": ("tokenbench",),
    "tokenbench.sim": ("reducers", "tokenbench.model", "tokenbench.agent", "tokenbench.train",
                       "tokenbench.cost", "tokenbench.run", "tokenbench.commands"),
    "tokenbench.control": ("reducers", "tokenbench.model", "tokenbench.agent", "tokenbench.train",
                           "tokenbench.run", "tokenbench.commands"),
    "tokenbench.metrics": ("reducers", "tokenbench.model", "tokenbench.agent", "tokenbench.train",
                           "tokenbench.run", "tokenbench.commands"),
    "tokenbench.model": ("tokenbench.agent", "tokenbench.train", "tokenbench.run", "tokenbench.commands",
                         "tokenbench.cost", "tokenbench.sim"),
    "tokenbench.cost": ("tokenbench.agent", "tokenbench.train", "tokenbench.run", "tokenbench.commands"),
    "tokenbench.agent": ("tokenbench.run", "tokenbench.commands", "tokenbench.cost"),
    "tokenbench.train": ("tokenbench.run", "tokenbench.commands"),
}
# the model's two sanctioned reads of the simulator package: its sensor contract and instruction bank
ALLOWED = {"tokenbench.model": ("tokenbench.sim.spec", "tokenbench.sim.instructions")}


def imported_modules(path: Path) -> list[str]:
    """Every module an `import` / `from ... import` in the file names, relative imports resolved."""
    package = list(path.relative_to(ROOT).with_suffix("").parts[:-1])
    names = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            module = ".".join(base + ([node.module] if node.module else []))
            # `from pkg import sub` may import a submodule: record pkg.sub as well as pkg
            names += ([module] if node.module else []) + [f"{module}.{alias.name}" for alias in node.names]
    return names


def matches(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def test_relative_imports_resolve() -> None:
    names = imported_modules(ROOT / "tokenbench" / "agent" / "policy.py")
    assert "tokenbench.model.build" in names
    assert "tokenbench.train.loading" in names  # a lazy import inside a function is still seen
    assert "tokenbench.agent.policy" in imported_modules(ROOT / "tokenbench" / "agent" / "__init__.py")
    drive = imported_modules(ROOT / "tokenbench" / "commands" / "drive.py")
    assert "tokenbench.errors" in drive  # `from ..errors import UsageError`, module level
    assert "tokenbench.agent.policy" in drive  # `from ..agent.policy import ...`, inside a function
    assert "tokenbench.sim.policy.Policy" in drive  # `from ..sim.policy import Policy`: names recorded too


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_imports_respect_the_layering(package: str) -> None:
    folder = ROOT.joinpath(*package.split("."))
    files = sorted(folder.rglob("*.py"))
    assert files, f"no sources under {folder}"
    allowed = ALLOWED.get(package, ())
    bad = [
        f"{path.relative_to(ROOT)} imports {module}"
        for path in files
        for module in imported_modules(path)
        if any(matches(module, p) for p in FORBIDDEN[package])
        and not any(matches(module, a) for a in allowed)
    ]
    assert not bad, "\n".join(bad)
