"""Whether the code a result measured has changed since its commit, compared as code.

A result measures the definitions its script reaches: the modules reachable from the
script by imports (`closure`: the script's own imports, those of the ``experiments/``
helpers it imports, and transitively each ``shfit`` module's, at module level or inside
a function, read with `ast`, nothing imported; a name imported from a package counts as
the module whose ``from .x import name`` re-exports it; ``shfit/__init__.py``'s
re-exports are not followed), and in them the top-level definitions (function, class,
assignment) the script reaches *by name* (`reached`): the names the script uses, then
the names each reached definition uses, a name used in a module resolving to that
module's own definition when it has one and otherwise to the definitions of that name
anywhere in the closure.

Each definition is fingerprinted by its name and its syntax tree (`fingerprint`:
``ast.dump`` with docstrings removed and import statements ignored), so moving a
function to another file, or rewriting the imports, leaves the fingerprint as it was.
The old definitions are read at the result's commit (``git ls-tree`` / ``git show``),
the current ones from the working tree; `changed_definitions` names each ``shfit``
definition reached then or now whose fingerprints differ (``changed``), that is new
(``appeared``) or gone (``vanished``). Definitions of the benchmark script and of the
``experiments/`` helpers are followed but not compared (a change to the benchmark
itself leaves its result fresh).

Pure standard library (no jax).
"""

from __future__ import annotations

import ast
import copy
import subprocess
from pathlib import Path

#: The package whose definitions a result measures, and the benchmarks' own package
#: (followed, not compared).
PACKAGE = "shfit"
BENCHMARKS = "experiments"
#: Module-level names that are no measured code.
IGNORED = frozenset({"__all__"})


# --------------------------------------------------------------------------------------
# Source trees: the working tree and a commit's


class WorkTree:
    """The files under ``root`` as they are now."""

    def __init__(self, root: Path):
        self.root = Path(root)

    def exists(self, path: str) -> bool:
        return (self.root / path).is_file()

    def read(self, path: str) -> str | None:
        try:
            return (self.root / path).read_text()
        except (OSError, ValueError):
            return None


class CommitTree:
    """The files of ``commit`` in the git repository at ``root`` (``git ls-tree``,
    ``git show``); `ok` False when git could not list them."""

    def __init__(self, root: Path, commit: str):
        self.root, self.commit = Path(root), commit
        r = _git(self.root, "ls-tree", "-r", "--name-only", commit)
        self.ok = r is not None and r.returncode == 0
        self.files = set(r.stdout.splitlines()) if self.ok else set()
        self._text: dict[str, str | None] = {}

    def exists(self, path: str) -> bool:
        return path in self.files

    def read(self, path: str) -> str | None:
        if path not in self._text:
            r = _git(self.root, "show", f"{self.commit}:{path}") if path in self.files \
                else None
            self._text[path] = r.stdout if r is not None and r.returncode == 0 else None
        return self._text[path]


def _git(root: Path, *args) -> subprocess.CompletedProcess | None:
    try:
        return subprocess.run(("git", *args), cwd=root, capture_output=True, text=True,
                              timeout=20)
    except (OSError, subprocess.SubprocessError):
        return None


def _parse(tree, path: str) -> ast.Module:
    text = tree.read(path)
    try:
        return ast.parse(text or "", path)
    except (SyntaxError, ValueError):
        return ast.Module(body=[], type_ignores=[])


# --------------------------------------------------------------------------------------
# The modules a script reaches by imports


def module_file(tree, module: str) -> str | None:
    """The file of a dotted module in ``tree`` (``shfit.render.image`` ->
    ``shfit/render/image.py`` or ``shfit/render/image/__init__.py``), None when none."""
    base = module.replace(".", "/")
    for p in (f"{base}.py", f"{base}/__init__.py"):
        if tree.exists(p):
            return p
    return None


def _package_exports(tree, package: str) -> dict[str, str]:
    """``name -> module`` of the ``from .x import name`` lines of a package's
    ``__init__.py`` (what ``from package import name`` resolves to)."""
    p = module_file(tree, package)
    out: dict[str, str] = {}
    if p is None or not p.endswith("__init__.py"):
        return out
    for node in ast.walk(_parse(tree, p)):
        if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module:
            for a in node.names:
                out[a.asname or a.name] = f"{package}.{node.module}"
    return out


def _imports(tree, path: str, package: str) -> set[str]:
    """Dotted modules imported anywhere in ``path`` (``package``: the file's own
    package, for relative imports; a bare ``_helper`` beside a benchmark (the form before
    the benchmarks were a package) as ``experiments._helper``)."""
    out: set[str] = set()
    for node in ast.walk(_parse(tree, path)):
        if isinstance(node, ast.Import):
            out.update(_bare(tree, a.name) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")
                parts = parts[:len(parts) - (node.level - 1)]
                mod = ".".join(parts + ([node.module] if node.module else []))
            else:
                mod = _bare(tree, node.module or "")
            exports = _package_exports(tree, mod)
            for a in node.names:
                sub = f"{mod}.{a.name}"
                if module_file(tree, sub) is not None:
                    out.add(sub)  # a submodule (from shfit import render)
                elif a.name in exports:
                    out.add(exports[a.name])  # a re-exported name: its module
                else:
                    out.add(mod)  # a name defined in mod itself
    return out


def _bare(tree, module: str) -> str:
    if "." not in module and module.startswith("_") and \
            module_file(tree, f"{BENCHMARKS}.{module}") is not None:
        return f"{BENCHMARKS}.{module}"
    return module


def _followed(module: str) -> bool:
    return module.split(".")[0] in (PACKAGE, BENCHMARKS)


def closure(tree, script: str) -> list[str]:
    """The files (paths from the root) ``script`` reaches by imports in ``tree``, itself
    first: `PACKAGE` and `BENCHMARKS` modules, not ``shfit/__init__.py``."""
    if not tree.exists(script):
        return []
    parts = script[:-len(".py")].split("/")
    package = ".".join(parts[:-1] if parts[-1] != "__init__" else parts[:-1])
    seen, order = set(), []
    todo = [(script, package)]
    while todo:
        path, package = todo.pop()
        if path in seen:
            continue
        seen.add(path)
        order.append(path)
        for mod in _imports(tree, path, package):
            if not _followed(mod):
                continue
            p = module_file(tree, mod)
            if p is None or p == f"{PACKAGE}/__init__.py":
                continue  # the package's re-exports are not followed
            todo.append((p, mod if p.endswith("__init__.py") else mod.rpartition(".")[0]))
    return order


# --------------------------------------------------------------------------------------
# Definitions: fingerprints and the names they use


def _strip(node: ast.AST) -> ast.AST:
    """A copy of ``node`` without docstrings and import statements."""
    node = copy.deepcopy(node)
    for n in ast.walk(node):
        for field in ("body", "orelse", "finalbody"):
            body = getattr(n, field, None)
            if not isinstance(body, list) or not body or not isinstance(body[0], ast.stmt):
                continue
            if field == "body" and isinstance(n, _DOCUMENTED) and _is_doc(body[0]):
                body = body[1:]
            body = [b for b in body if not isinstance(b, ast.Import | ast.ImportFrom)]
            setattr(n, field, body or ([ast.Pass()] if field == "body" else []))
    return node


_DOCUMENTED = ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef


def _is_doc(stmt: ast.stmt) -> bool:
    return isinstance(stmt, ast.Expr) and isinstance(stmt.value, ast.Constant) and \
        isinstance(stmt.value.value, str)


def fingerprint(node: ast.AST) -> str:
    """A definition's code: ``ast.dump`` without docstrings and imports."""
    return ast.dump(_strip(node))


def _uses(node: ast.AST) -> set[str]:
    """The names ``node`` uses: names, attributes, and names imported inside it."""
    out: set[str] = set()
    for n in ast.walk(node):
        if isinstance(n, ast.Name):
            out.add(n.id)
        elif isinstance(n, ast.Attribute):
            out.add(n.attr)
        elif isinstance(n, ast.alias):
            out.add(n.name.rpartition(".")[2])
            if n.asname:
                out.add(n.asname)
    return out


def _targets(node: ast.AST) -> list[str]:
    if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
        return [node.name]
    if isinstance(node, ast.Assign | ast.AugAssign | ast.AnnAssign):
        targets = node.targets if isinstance(node, ast.Assign) else [node.target]
        return [n.id for t in targets for n in ast.walk(t) if isinstance(n, ast.Name)]
    return []


def _top_level(body):
    for node in body:
        if isinstance(node, ast.If | ast.Try):
            yield from _top_level(node.body + node.orelse + getattr(node, "finalbody", [])
                                  + [b for h in getattr(node, "handlers", []) for b in h.body])
        else:
            yield node


class Module:
    """One file's top-level definitions: ``defs`` name -> [(fingerprint, names used)],
    ``aliases`` (``from x import a as b``: b -> a) and ``uses`` (the whole file's)."""

    def __init__(self, path: str, text: str | None):
        try:
            mod = ast.parse(text or "", path)
        except (SyntaxError, ValueError):
            mod = ast.Module(body=[], type_ignores=[])
        self.path = path
        self.defs: dict[str, list[tuple[str, set[str]]]] = {}
        self.aliases: dict[str, str] = {}
        self.uses = _uses(mod)
        for node in _top_level(mod.body):
            if isinstance(node, ast.Import | ast.ImportFrom):
                for a in node.names:
                    if a.asname:
                        self.aliases[a.asname] = a.name.rpartition(".")[2]
                continue
            for name in _targets(node):
                if name not in IGNORED:
                    self.defs.setdefault(name, []).append((fingerprint(node), _uses(node)))


_MODULES: dict[tuple[str, str | None], Module] = {}


def module(tree, path: str) -> Module:
    """`Module` of ``path`` in ``tree``, parsed once per text."""
    key = (path, tree.read(path))
    if key not in _MODULES:
        _MODULES[key] = Module(*key)
    return _MODULES[key]


def reached(tree, script: str) -> dict[str, list[tuple[str, str]]]:
    """The `PACKAGE` definitions ``script`` reaches by name in ``tree`` (module
    docstring): name -> sorted ``(path, fingerprint)``."""
    mods = [module(tree, p) for p in closure(tree, script)]
    if not mods:
        return {}
    by_name: dict[str, list[Module]] = {}
    for m in mods:
        for name in m.defs:
            by_name.setdefault(name, []).append(m)

    def resolve(m: Module, names: set[str]) -> list[tuple[Module, str]]:
        """Where ``m``'s use of each name leads: its own definition, else every one."""
        out = []
        for n in names | {m.aliases[x] for x in names if x in m.aliases}:
            out += [(d, n) for d in ([m] if n in m.defs else by_name.get(n, ()))]
        return out

    seen: set[tuple[str, str]] = set()
    todo = list(resolve(mods[0], mods[0].uses))
    while todo:
        m, n = todo.pop()
        if (m.path, n) in seen:
            continue
        seen.add((m.path, n))
        for _, uses in m.defs[n]:
            todo.extend(resolve(m, uses))
    out: dict[str, list[tuple[str, str]]] = {}
    paths = {m.path: m for m in mods}
    for path, n in seen:
        if path.startswith(f"{PACKAGE}/"):
            out.setdefault(n, []).extend((path, fp) for fp, _ in paths[path].defs[n])
    return {n: sorted(v) for n, v in out.items()}


def changed_definitions(root: Path, commit: str, scripts: tuple[str, ...]
                        ) -> tuple[list[str], int] | None:
    """The `PACKAGE` definitions reached from the script (the first of ``scripts`` that
    each tree holds) whose code differs between ``commit`` and the working tree at
    ``root``, each as ``name (path)`` with ``appeared`` / ``vanished`` where it is new or
    gone; and how many definitions are reached now. None when git cannot read
    ``commit``."""
    old_tree, new_tree = CommitTree(root, commit), WorkTree(root)
    if not old_tree.ok:
        return None
    old = reached(old_tree, next((s for s in scripts if old_tree.exists(s)), scripts[0]))
    new = reached(new_tree, next((s for s in scripts if new_tree.exists(s)), scripts[0]))
    out = []
    for name in sorted(set(old) | set(new)):
        a = sorted(fp for _, fp in old.get(name, []))
        b = sorted(fp for _, fp in new.get(name, []))
        if a == b:
            continue
        where = (new.get(name) or old[name])[0][0]
        how = "appeared, " if not a else ("vanished, " if not b else "")
        out.append(f"{name} ({how}{where})")
    return out, len(new)
