"""The shape of ``shwm_jax/run/``: no function (or method, or nested function) longer than
``MAX_LINES`` lines, so that each reads as one step.  A function's span is ``end_lineno - lineno +
1`` of its ``def`` (decorators excluded: ``ast`` puts ``lineno`` on the ``def`` line), docstring
and body included."""

from __future__ import annotations

import ast
from pathlib import Path

import shwm_jax.run

MAX_LINES = 80
RUN_DIR = Path(shwm_jax.run.__file__).resolve().parent


def long_functions(source: str, limit: int = MAX_LINES) -> list[tuple[str, int, int]]:
    """(qualified name, first line, span) of every function of ``source`` spanning more than ``limit``."""
    out = []

    def visit(node, prefix):
        for child in ast.iter_child_nodes(node):
            name = f"{prefix}{getattr(child, 'name', '')}"
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef):
                span = child.end_lineno - child.lineno + 1
                if span > limit:
                    out.append((name, child.lineno, span))
                visit(child, f"{name}.")
            elif isinstance(child, ast.ClassDef):
                visit(child, f"{name}.")
            else:
                visit(child, prefix)

    visit(ast.parse(source), "")
    return out


def test_the_span_counts_the_def_line_to_the_last_line_without_decorators():
    body = "\n".join(f"    x{i} = {i}" for i in range(78))
    src = f"@staticmethod\ndef f():\n    '''doc'''\n{body}\n"  # def + docstring + 78 lines = 80
    assert long_functions(src) == []
    src = f"class A:\n    def g(self):\n        pass\n{src}    y = 1\n"  # f: one line more, from line 5
    assert long_functions(src) == [("f", 5, 81)]
    nested = "class B:\n    def h(self):\n        def inner():\n            return 1\n        return inner\n"
    assert long_functions(nested, 2) == [("B.h", 2, 4), ("B.h.inner", 3, 2)][:1]
    assert long_functions(nested, 1) == [("B.h", 2, 4), ("B.h.inner", 3, 2)]


def test_no_function_in_shwm_jax_run_is_longer_than_80_lines():
    modules = sorted(RUN_DIR.glob("*.py"))
    assert len(modules) > 10, modules
    offenders = [
        f"{path.name}:{line} {name} ({span} lines)"
        for path in modules
        for name, line, span in long_functions(path.read_text())
    ]
    assert not offenders, f"functions over {MAX_LINES} lines in shwm_jax/run/: " + "; ".join(offenders)
