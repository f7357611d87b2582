"""No function in colloc/ or bench/ is over 80 lines or 8 parameters without saying why.

A function may be that large only with a ``# size: <reason>`` comment on one of the three lines
above its ``def`` (decorators included) or the first three lines of its body: a Warp kernel takes
each array as its own argument, for example. The generated MAVLink dialect is exempt (mavgen writes
one argument per message field).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ROOTS = (REPO / "colloc", REPO / "bench")
EXEMPT = (REPO / "colloc" / "mavlink" / "generated",)
MAX_LINES = 80
MAX_PARAMS = 8
MARK = "# size:"


def parameters(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> list[str]:
    """The parameters a caller passes (``self``/``cls`` not counted, ``*args``/``**kw`` counted)."""
    a = fn.args
    names = [x.arg for x in a.posonlyargs + a.args + a.kwonlyargs if x.arg not in ("self", "cls")]
    names += [f"*{a.vararg.arg}"] if a.vararg else []
    names += [f"**{a.kwarg.arg}"] if a.kwarg else []
    return names


def has_reason(fn: ast.FunctionDef | ast.AsyncFunctionDef, lines: list[str]) -> bool:
    top = min([fn.lineno] + [d.lineno for d in fn.decorator_list]) - 1  # 0-based first line
    body = fn.body[0].lineno - 1
    around = lines[max(0, top - 3):top] + lines[fn.lineno - 1:body + 3]
    return any(MARK in line for line in around)


def oversized(path: Path) -> list[str]:
    """``name:line (N lines, M parameters)`` for each oversized function without a reason."""
    src = path.read_text()
    lines = src.splitlines()
    found = []
    for node in ast.walk(ast.parse(src, str(path))):
        if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        n_lines = node.end_lineno - node.lineno + 1
        n_params = len(parameters(node))
        if (n_lines > MAX_LINES or n_params > MAX_PARAMS) and not has_reason(node, lines):
            found.append(f"{node.name}:{node.lineno} ({n_lines} lines, {n_params} parameters)")
    return found


def sources() -> list[Path]:
    return [p for root in ROOTS for p in sorted(root.rglob("*.py"))
            if not any(p.is_relative_to(e) for e in EXEMPT)]


def test_no_oversized_function_without_a_reason():
    found = [f"{p.relative_to(REPO)} {f}" for p in sources() for f in oversized(p)]
    assert not found, ("functions over 80 lines or 8 parameters with no '# size:' reason "
                       "(split them, or say why they are whole):\n  " + "\n  ".join(found))


@pytest.mark.parametrize("body, flagged", [
    ("def f(a, b, c, d, e, f, g, h, i):\n    return a\n", True),
    ("# size: each array is one Warp argument\ndef f(a, b, c, d, e, f, g, h, i):\n    return a\n",
     False),
    ("def f(a, b, c, d, e, f, g, h, i):\n    # size: mirrors the wire format\n    return a\n",
     False),
    ("class C:\n    def m(self, a, b, c, d, e, f, g, h):\n        return a\n", False),
    ("def f():\n" + "    x = 1\n" * 81, True),
])
def test_the_check_flags_what_it_should(tmp_path, body, flagged):
    probe = tmp_path / "probe.py"
    probe.write_text(body)
    assert bool(oversized(probe)) is flagged
