"""A static check that no SQL is built from strings: an AST scan of the project's source.

A call is a SQL call when it is ``text(...)`` (SQLAlchemy) or a method named
``execute``, ``executemany``, ``executescript``, ``exec_driver_sql`` or
``exec``. Its first argument is unsafe when it is, or is a local name
assigned from (``=`` or ``+=``, anywhere in the enclosing function):

* an f-string with a non-constant part,
* a ``%`` format or a ``.format(...)`` call (but psycopg's composition
  ``sql.SQL("... {} ...").format(sql.Identifier(name), ...)`` of a literal,
  which quotes every identifier and value it puts in),
* a ``+`` concatenation or a ``"sep".join(...)`` with a non-constant part.

Constant parts are literals, module-level names bound to a literal
(``BUSY_TIMEOUT_MS = 60_000``) and numbers made by ``int(...)``: they cannot
carry SQL (SQLite's ``PRAGMA`` takes no bound parameter). Values
belong in bound parameters (``text("... = :x")`` with ``{"x": value}``) or
SQLAlchemy Core expressions.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

SQL_METHODS = frozenset({"execute", "executemany", "executescript", "exec_driver_sql", "exec"})


@dataclass(frozen=True)
class Finding:
    path: str
    line: int
    call: str
    why: str

    def __str__(self) -> str:
        return f"{self.path}:{self.line}: {self.call}(...) takes SQL built from {self.why}"


def _call_name(node: ast.Call) -> str | None:
    func = node.func
    if isinstance(func, ast.Name) and func.id == "text":
        return "text"
    if isinstance(func, ast.Attribute) and (func.attr in SQL_METHODS or func.attr == "text"):
        return func.attr
    return None


class _Scope:
    """Assignments to plain names, in one function (or the module)."""

    def __init__(self, body: list[ast.stmt]) -> None:
        self.values: dict[str, list[ast.expr]] = {}
        for node in _walk_shallow(body):
            if isinstance(node, ast.Assign):
                for target in node.targets:
                    if isinstance(target, ast.Name):
                        self.values.setdefault(target.id, []).append(node.value)
            elif isinstance(node, (ast.AugAssign, ast.AnnAssign)) and isinstance(node.target, ast.Name):
                if node.value is not None:
                    self.values.setdefault(node.target.id, []).append(
                        ast.BinOp(left=ast.Name(id=node.target.id), op=ast.Add(), right=node.value)
                        if isinstance(node, ast.AugAssign) else node.value
                    )


def _walk_shallow(body: list[ast.stmt]):
    """Every node of ``body`` without descending into nested functions or classes."""
    stack: list[ast.AST] = list(body)
    while stack:
        node = stack.pop()
        yield node
        for child in ast.iter_child_nodes(node):
            if not isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef, ast.Lambda)):
                stack.append(child)


class _Checker:
    def __init__(self, module: ast.Module) -> None:
        self.literals = {
            name for name, values in _Scope(module.body).values.items()
            if len(values) == 1 and isinstance(values[0], ast.Constant)
        }

    def constant(self, node: ast.expr) -> bool:
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "int":
            return True  # a number: no SQL in it
        return isinstance(node, ast.Constant) or (isinstance(node, ast.Name) and node.id in self.literals)

    def unsafe(self, node: ast.expr, scope: _Scope, seen: frozenset[str] = frozenset()) -> str | None:
        """Why ``node`` is SQL built from strings, or ``None``."""
        if isinstance(node, ast.JoinedStr):
            parts = [v.value for v in node.values if isinstance(v, ast.FormattedValue)]
            return "an f-string" if any(not self.constant(p) for p in parts) else None
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Mod):
            return "a % format"
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Add):
            sides = (node.left, node.right)
            for side in sides:
                why = self.unsafe(side, scope, seen)
                if why:
                    return why
            return None if all(self._safe_operand(s, scope, seen) for s in sides) else "a concatenation"
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            if node.func.attr == "format" and not _psycopg_composition(node.func.value):
                return "a .format() call"
            if node.func.attr == "join" and isinstance(node.func.value, ast.Constant):
                items = node.args[0] if node.args else None
                if not (isinstance(items, (ast.List, ast.Tuple)) and all(self.constant(e) for e in items.elts)):
                    return "a str.join"
        if isinstance(node, ast.Name) and node.id not in seen:
            for value in scope.values.get(node.id, ()):
                why = self.unsafe(value, scope, seen | {node.id})
                if why:
                    return f"{why} (via {node.id!r})"
        return None

    def _safe_operand(self, node: ast.expr, scope: _Scope, seen: frozenset[str]) -> bool:
        if self.constant(node):
            return True
        if isinstance(node, ast.Name) and node.id in scope.values and node.id not in seen:
            return all(self._safe_operand(v, scope, seen | {node.id}) for v in scope.values[node.id])
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Add):
            return self._safe_operand(node.left, scope, seen) and self._safe_operand(node.right, scope, seen)
        return isinstance(node, ast.JoinedStr) and self.unsafe(node, scope, seen) is None


def scan_source(source: str, path: str = "<string>") -> list[Finding]:
    """Findings in one module's source."""
    module = ast.parse(source, filename=path)
    checker = _Checker(module)
    findings = []
    scopes: list[tuple[list[ast.stmt], _Scope]] = [(module.body, _Scope(module.body))]
    scopes += [(f.body, _Scope(f.body)) for f in ast.walk(module) if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef))]
    for body, scope in scopes:
        for node in _walk_shallow(body):
            if isinstance(node, ast.Call) and node.args and (name := _call_name(node)):
                why = checker.unsafe(node.args[0], scope)
                if why:
                    findings.append(Finding(path, node.lineno, name, why))
    return sorted(set(findings), key=lambda f: (f.path, f.line))


def scan_tree(root: Path, packages: tuple[str, ...] = ("service", "ingest")) -> tuple[list[Finding], int]:
    """Findings in every ``.py`` file of ``packages`` under ``root``, and how many files were read."""
    findings, files = [], 0
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            files += 1
            findings += scan_source(path.read_text(encoding="utf-8"), str(path.relative_to(root)))
    return findings, files


def _psycopg_composition(receiver: ast.expr) -> bool:
    """Whether ``receiver`` is ``<module>.SQL("literal")``: psycopg's ``sql.SQL``, whose ``format`` quotes its parts."""
    return (isinstance(receiver, ast.Call) and isinstance(receiver.func, ast.Attribute) and receiver.func.attr == "SQL"
            and len(receiver.args) == 1 and isinstance(receiver.args[0], ast.Constant)
            and isinstance(receiver.args[0].value, str))
