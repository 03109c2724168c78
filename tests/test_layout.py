"""The package's layering: envs <- core <- analysis <- run (each imports only what is left of it).

``shwm_jax.core`` is the paper (env-agnostic maths, Algorithm 1 as a pure function), ``analysis``
turns results into statistics, tables and figures, ``run`` drives training (runner, devices,
checkpoints, CLI).  Every import statement is checked, including function-local ones.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ALLOWED = {  # sub-package -> the shwm_jax modules its code may import
    "core": ("shwm_jax.core",),
    "analysis": ("shwm_jax.core", "shwm_jax.analysis"),
    "run": ("shwm_jax.core", "shwm_jax.analysis", "shwm_jax.run", "shwm_jax"),
}


def imported_modules(source: str, package: str) -> list[tuple[int, str]]:
    """(line, dotted module) of every ``import x`` / ``from x import y`` in ``source`` (relative
    ones resolved against ``package``; ``from shwm_jax[.sub] import m`` gives ``shwm_jax[.sub].m``)."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            out += [
                (node.lineno, f"{base}.{a.name}" if base in ("shwm_jax", *ALLOWED_PKGS) else base)
                for a in node.names
            ]
    return out


ALLOWED_PKGS = tuple(f"shwm_jax.{s}" for s in ALLOWED)


def ours(module: str) -> bool:
    return module == "shwm_jax" or module.startswith("shwm_jax.")


def allowed(module: str, prefixes: tuple[str, ...]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def file_imports(path: Path) -> list[tuple[int, str]]:
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    return imported_modules(path.read_text(), package)


@pytest.mark.parametrize("sub", sorted(ALLOWED))
def test_each_sub_package_imports_only_the_layers_below_it(sub):
    files = sorted((ROOT / "shwm_jax" / sub).glob("*.py"))
    assert len(files) >= 5, f"shwm_jax/{sub} should hold its modules"
    bad = [
        f"{f.relative_to(ROOT)}:{line} imports {mod}"
        for f in files
        for line, mod in file_imports(f)
        if ours(mod) and not allowed(mod, ALLOWED[sub])
    ]
    assert not bad, f"shwm_jax.{sub} may import only {ALLOWED[sub]}:\n" + "\n".join(bad)


def test_envs_import_nothing_from_shwm_jax():
    bad = [f"{f.name}:{line} imports {m}" for f in (ROOT / "envs").glob("*.py")
           for line, m in file_imports(f) if ours(m)]  # fmt: skip
    assert not bad, "\n".join(bad)


def test_the_top_level_package_holds_only_entry_points():
    top = sorted(p.name for p in (ROOT / "shwm_jax").glob("*.py"))
    assert top == ["__init__.py", "__main__.py", "experiments.py"], top


def test_the_checker_sees_a_violation():
    src = "import numpy\ndef f():\n    from shwm_jax.run import runner\n    from ..analysis import stats\n"
    mods = [m for _, m in imported_modules(src, "shwm_jax.core")]
    assert mods == ["numpy", "shwm_jax.run.runner", "shwm_jax.analysis.stats"]
    assert not allowed("shwm_jax.run.runner", ALLOWED["core"])
    assert not allowed("shwm_jax.analysis.stats", ALLOWED["core"])
    assert allowed("shwm_jax.core.ppo", ALLOWED["analysis"]) and not allowed("shwm_jax", ALLOWED["analysis"])
