"""The one-way layers of ``niva/``: base -> data -> model -> sim -> wosac -> jobs -> cli.

A module imports from its own layer and the layers below it, never from one above; and no module below the jobs
starts the command line in a subprocess (``python -m niva.cli ...``): a lower layer never starts a higher one. The
modules are parsed with ``ast`` (nothing is imported), so the check costs a second and sees imports inside
functions and ``TYPE_CHECKING`` blocks too.

The base layer is the package root: ``niva/__init__.py`` and every top-level module outside the layer folders
(``errors``, ``atomic``, ``procs``, ``grouping``, ``executor``, ``devices``, ``memory``, ...). Why: they hold the
conventions every layer shares - the error class and exit code, atomic writes, worker lifetime, the executor
seam, the device names - and import nothing of ``niva`` beyond each other, so any layer may use them. A new
top-level module is base by construction and held to that rule. The command line is the package ``niva/cli/``,
the top layer, and the only one that parses arguments (``argparse``): every layer below is called with typed
parameters.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[2] / "niva"
LAYERS = ("base", "data", "model", "sim", "wosac", "jobs", "cli")
LAUNCHERS = frozenset({"jobs", "cli"})  # the layers that may start `niva` commands as processes
SPAWNERS = frozenset({"subprocess", "os.system", "os.popen", "os.execv", "os.execvp", "os.execl", "os.execlp",
                      "os.spawnv", "os.spawnl", "os.posix_spawn"})

# (importing module, imported module) -> why this upward import is right. Keep it short; every entry must be used.
ALLOWED: dict[tuple[str, str], str] = {}


@dataclass(frozen=True)
class Violation:
    module: str
    line: int
    what: str

    def __str__(self) -> str:
        return f"{self.module}:{self.line}: {self.what}"


def module_names(root: Path) -> dict[str, Path]:
    """Dotted module name -> file, for every ``.py`` under ``root`` (a package folder named like the package)."""
    out = {}
    for path in sorted(root.rglob("*.py")):
        parts = path.relative_to(root.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


def layer_of(module: str) -> str | None:
    """The layer of a module of the package (None: not the package's)."""
    parts = module.split(".")
    if parts[0] != PACKAGE.name:
        return None
    if len(parts) > 1 and parts[1] in LAYERS:
        return parts[1]
    return "base"


def _imports(tree: ast.Module, module: str, is_package: bool, known: set[str]) -> Iterator[tuple[int, str]]:
    """(line, imported module of the package) for every import statement and ``importlib.import_module("...")``."""
    package = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: resolve against this module's package
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*anchor, *([base] if base else [])])
            for alias in node.names:  # `from niva import jobs` imports the module niva.jobs
                yield node.lineno, f"{base}.{alias.name}" if f"{base}.{alias.name}" in known else base
        elif (isinstance(node, ast.Call) and _dotted(node.func) in ("importlib.import_module", "import_module")
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            yield node.lineno, node.args[0].value


def _dotted(node: ast.AST) -> str:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        return f"{_dotted(node.value)}.{node.attr}"
    return ""


def _docstrings(tree: ast.Module) -> set[int]:
    """ids of the docstring constants (text about the CLI is not a call of it)."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                out.add(id(first.value))
    return out


def _cli_invocations(tree: ast.Module) -> Iterator[int]:
    """Lines that name the CLI as a command: the module ``"niva.cli"`` (``python -m niva.cli ...``, as a list item or
    in a command line) or a command list that starts with the console script ``"niva"``."""
    docs = _docstrings(tree)
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs \
                and (node.value == "niva.cli" or "-m niva.cli" in node.value):
            yield node.lineno
        elif isinstance(node, (ast.List, ast.Tuple)) and node.elts and isinstance(node.elts[0], ast.Constant) \
                and node.elts[0].value == "niva":
            yield node.lineno


def _spawns(tree: ast.Module) -> bool:
    """Whether the module starts processes (``subprocess``, ``os.system``/``exec*``/``spawn*``)."""
    for node in ast.walk(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
            if "subprocess" in names:
                return True
        if isinstance(node, ast.Call) and _dotted(node.func) in SPAWNERS:
            return True
    return False


def check_layers(root: Path = PACKAGE, allowed: dict[tuple[str, str], str] | None = None) -> list[Violation]:
    """Every upward import and every CLI subprocess below the jobs, in the package at ``root``."""
    allowed = ALLOWED if allowed is None else allowed
    modules = module_names(root)
    known = set(modules)
    out = []
    for module, path in modules.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        mine = layer_of(module)
        for line, target in sorted(set(_imports(tree, module, path.name == "__init__.py", known))):
            theirs = layer_of(target)
            if theirs is None or LAYERS.index(theirs) <= LAYERS.index(mine) or (module, target) in allowed:
                continue
            out.append(Violation(module, line, f"[{mine}] imports {target} [{theirs}], a layer above"))
        if mine not in LAUNCHERS and _spawns(tree):
            out += [Violation(module, line, f"[{mine}] starts the niva command line in a subprocess; call the "
                                            "function instead (or move this to niva.jobs)")
                    for line in _cli_invocations(tree)]
    return out


def _used_allowances(root: Path = PACKAGE) -> set[tuple[str, str]]:
    modules = module_names(root)
    used = set()
    for module, path in modules.items():
        tree = ast.parse(path.read_text())
        for _, target in _imports(tree, module, path.name == "__init__.py", set(modules)):
            if (module, target) in ALLOWED:
                used.add((module, target))
    return used


# ------------------------------------------------------------------------------------------------ the tests


def test_imports_go_down_the_layers_only():
    violations = check_layers()
    assert not violations, "imports against the layers (base -> data -> model -> sim -> wosac -> jobs -> cli):\n" + \
        "\n".join(map(str, violations))


def test_argument_parsing_lives_in_the_cli_package():
    modules = module_names(PACKAGE)
    parsers = sorted(module for module, path in modules.items() if layer_of(module) != "cli"
                     and any(target == "argparse" for _, target in
                             _imports(ast.parse(path.read_text()), module, path.name == "__init__.py", set(modules))))
    assert not parsers, f"argparse outside niva/cli/ (move the options into the CLI package): {parsers}"


def test_every_allowance_has_a_reason_and_is_still_needed():
    assert all(isinstance(why, str) and why.strip() for why in ALLOWED.values())
    assert set(ALLOWED) == _used_allowances(), "remove the allow-list entries no module needs any more"


def test_every_module_has_a_layer():
    modules = module_names(PACKAGE)
    assert {layer_of(m) for m in modules} <= set(LAYERS)
    assert layer_of("niva.cli") == "cli" and layer_of("niva.errors") == "base" and layer_of("niva") == "base"
    assert layer_of("niva.sim.runner") == "sim" and layer_of("numpy") is None


def _package(tmp_path: Path, files: dict[str, str]) -> Path:
    root = tmp_path / "niva"
    for name, text in {"__init__.py": "", "errors.py": "", **files}.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        for parent in path.relative_to(root).parents:
            (root / parent / "__init__.py").touch()
        path.write_text(text)
    return root


def test_the_checker_catches_an_upward_import(tmp_path):
    root = _package(tmp_path, {
        "sim/runner.py": "from niva.wosac.submission import export\nfrom niva.model import config\n",
        "sim/lazy.py": "def f():\n    import niva.jobs.prepare\n",
        "sim/relative.py": "from ..wosac import submission\nfrom . import runner\n",
        "sim/dynamic.py": "import importlib\nimportlib.import_module('niva.cli')\n",
        "data/features.py": "from niva import model\n",
        "errors.py": "from niva.data import features\n",
        "model/config.py": "", "wosac/submission.py": "", "jobs/prepare.py": "",
        "cli/__init__.py": "import niva.jobs.prepare\n",
    })
    found = {(v.module, v.line) for v in check_layers(root, allowed={})}
    assert found == {("niva.sim.runner", 1), ("niva.sim.lazy", 2), ("niva.sim.relative", 1), ("niva.sim.dynamic", 2),
                     ("niva.data.features", 1), ("niva.errors", 1)}
    allowed = {("niva.sim.runner", "niva.wosac.submission"): "a reason"}
    assert ("niva.sim.runner", 1) not in {(v.module, v.line) for v in check_layers(root, allowed=allowed)}


def test_the_checker_catches_a_cli_subprocess_below_the_jobs(tmp_path):
    root = _package(tmp_path, {
        "model/train.py": '"""Runs `python -m niva.cli synth` (a docstring: not a call)."""\nimport subprocess\n'
                          'import sys\ncmd = [sys.executable, "-m", "niva.cli", "train"]\nsubprocess.run(cmd)\n',
        "sim/policy.py": 'import subprocess\nsubprocess.run(["niva", "train", "--profile", "cpu"])\n',
        "sim/quiet.py": '"""Mentions niva.cli in prose only."""\nimport subprocess\nsubprocess.run(["git"])\n',
        "jobs/stages.py": 'import subprocess\nsubprocess.run(["torchrun", "-m", "niva.cli", "train"])\n',
    })
    found = {(v.module, v.line) for v in check_layers(root, allowed={})}
    assert found == {("niva.model.train", 4), ("niva.sim.policy", 2)}


def test_niva_config_satisfies_the_feature_config_protocol():
    """The data layer types the model's config by a protocol it owns (``niva.data.features.FeatureConfig``)."""
    from niva.data.features import FeatureConfig
    from niva.model.config import NivaConfig

    assert isinstance(NivaConfig(), FeatureConfig)
    assert isinstance(NivaConfig.profile("cpu"), FeatureConfig)


def test_library_code_never_prints():
    """``print`` only in the CLI package: library code logs, job functions report through their ``Echo``."""
    root = Path(__file__).resolve().parents[2] / "niva"
    found = []
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root.parent).as_posix()
        if rel.startswith("niva/cli/"):
            continue
        for node in ast.walk(ast.parse(path.read_text(), filename=rel)):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "print":
                found.append(f"{rel}:{node.lineno}")
    assert not found, "print() outside niva/cli/: " + ", ".join(found)
