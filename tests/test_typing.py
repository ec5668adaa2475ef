"""The typing guarantee of the public API (docs/api.md, "Typing").

1. ``python -m mypy`` with the configuration in pyproject.toml (``[tool.mypy]``: every --strict
   flag on the modules that define the public names) passes;
2. the files mypy checks are exactly the modules of the public names (the table of
   ``ulscal/__init__.py``, and the module where each object is defined), so the list cannot drift;
3. every public function and class is fully annotated, checked on the objects themselves with
   `inspect` (every parameter and the return of a function; of a class, ``__init__`` and every
   public method, property and class method it defines);
4. the protocol enums that ``ulscal.protocol.table`` builds from its message table at run time
   are the ones it spells out for type checkers under ``if TYPE_CHECKING:``.

mypy keeps its cache in ``.mypy_cache`` of the checkout (git-ignored): a cold run takes about
20–30 s on 2 cores, a warm one about 1 s.
"""

from __future__ import annotations

import importlib
import inspect
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import ulscal

ROOT = Path(__file__).resolve().parents[1]
CONFIG = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["mypy"]
EMPTY = inspect.Parameter.empty


def _module_file(module: str) -> str:
    p = Path(*module.split("."))
    return (p / "__init__.py").as_posix() if (ROOT / p).is_dir() else p.with_suffix(".py").as_posix()


def public_modules() -> set[str]:
    """The root package, every module of the table and every module an object is defined in."""
    mods = {"ulscal"}
    for name, (module, _) in ulscal._LAZY.items():
        mods |= {module, getattr(ulscal, name).__module__}
    return mods


def test_mypy_passes_on_the_public_modules():
    r = subprocess.run([sys.executable, "-m", "mypy", "--config-file", "pyproject.toml"], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, f"mypy failed (exit {r.returncode}):\n{r.stdout}\n{r.stderr}"
    assert "Success: no issues found" in r.stdout, r.stdout


def test_mypy_checks_exactly_the_public_modules():
    assert sorted(CONFIG["files"]) == sorted(_module_file(m) for m in public_modules())
    # no public module is relaxed: every override is for third-party packages without types
    relaxed = [o["module"] for o in CONFIG.get("overrides", []) if set(o) - {"module", "ignore_missing_imports"}]
    assert relaxed == [], f"public modules with a relaxed mypy configuration: {relaxed}"
    ours = [m for o in CONFIG.get("overrides", []) for m in o["module"] if m.startswith("ulscal")]
    assert ours == [], ours


def _unannotated(fn: object, *, skip_first: bool = False) -> list[str]:
    sig = inspect.signature(fn)                   # type: ignore[arg-type]
    params = list(sig.parameters.values())[1 if skip_first else 0:]
    missing = [p.name for p in params if p.annotation is EMPTY]
    if sig.return_annotation is EMPTY:
        missing.append("return")
    return missing


def _class_members(cls: type) -> list[tuple[str, object, bool]]:
    """(name, function, takes self/cls) for ``__init__`` and each public method defined in ``cls``."""
    out = []
    for name, raw in vars(cls).items():
        if name.startswith("_") and name != "__init__":
            continue
        if isinstance(raw, property):
            out += [(f"{name}.fget", raw.fget, True)]
        elif isinstance(raw, (classmethod, staticmethod)):
            out.append((name, raw.__func__, isinstance(raw, classmethod)))
        elif inspect.isfunction(raw):
            out.append((name, raw, True))
    return out


PUBLIC = sorted(n for n in ulscal.__all__ if n != "__version__")


@pytest.mark.parametrize("name", PUBLIC)
def test_every_public_function_and_class_is_fully_annotated(name):
    obj = getattr(ulscal, name)
    if inspect.isclass(obj):
        if issubclass(obj, BaseException) and "__init__" not in vars(obj):
            return
        missing = {m: _unannotated(fn, skip_first=bound) for m, fn, bound in _class_members(obj)}
        # a dataclass's generated __init__ carries its fields' annotations
        missing = {m: v for m, v in missing.items() if v}
        assert not missing, f"ulscal.{name}: unannotated {missing}"
    else:
        assert inspect.isfunction(obj), (name, obj)
        missing = _unannotated(inspect.unwrap(obj))
        assert not missing, f"ulscal.{name}: unannotated {missing}"


def test_the_check_covers_every_module_with_a_public_name():
    for m in public_modules():
        importlib.import_module(m)


def test_the_static_protocol_enums_are_the_table():
    """`ulscal.protocol.table` builds its enums from the message table at run time and spells them
    out for type checkers under ``if TYPE_CHECKING:``; the two must not drift apart."""
    import ast
    import enum

    from ulscal.protocol import table

    tree = ast.parse((ROOT / "ulscal" / "protocol" / "table.py").read_text())
    block = next(n for n in tree.body if isinstance(n, ast.If) and ast.unparse(n.test) == "TYPE_CHECKING"
                 and any(isinstance(c, ast.ClassDef) for c in n.body))
    static = {c.name: {a.targets[0].id: ast.literal_eval(a.value) if not isinstance(a.value, ast.BinOp)
                       else ast.literal_eval(a.value.left) << ast.literal_eval(a.value.right)
                       for a in c.body if isinstance(a, ast.Assign)}
              for c in block.body if isinstance(c, ast.ClassDef)}
    names = {n for n in table.__all__ if isinstance(getattr(table, n), enum.EnumMeta)}
    assert set(static) == names
    for name in names:
        runtime = getattr(table, name)
        assert static[name] == {m.name: m.value for m in runtime}, name
        base = next(c for c in block.body if isinstance(c, ast.ClassDef) and c.name == name).bases[0]
        assert ast.unparse(base) == f"enum.{'IntFlag' if issubclass(runtime, enum.IntFlag) else 'IntEnum'}", name
