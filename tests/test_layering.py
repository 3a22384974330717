"""Layering runs one way: a module never imports (at the top or inside a function) a module
of a higher floor. The floors, bottom up:

  0  vio.errors                       the error type every layer raises
  1  vio.factors, vio.configs         measurement models; the configuration and its loader
  2  vio.datasets, vio.calib          readers, writers, the simulator; offline td calibration
  3  the estimator: vio.estimator, vio.init, vio.initializer, vio.pipeline, vio.frontend,
     vio.preprocess, vio.health, vio.observations, vio.mcap_out
  4  vio.eval                         evaluation and diagnosis (its probe runs get the
                                      estimator's runner passed down, never imported)
  5  the commands: vio.cli, vio.run, vio.demo
"""
from __future__ import annotations

import ast
import os
from pathlib import Path

import vio

ROOT = Path(vio.__file__).resolve().parent      # vio/ (its folders are symlinks)

FLOORS = [
    ("vio.errors", 0),
    ("vio.factors", 1), ("vio.configs", 1),
    ("vio.datasets", 2), ("vio.calib", 2),
    ("vio.eval", 4),
    ("vio.cli", 5), ("vio.run", 5), ("vio.demo", 5),
    ("vio", 3),                                  # everything else in vio/: the estimator
]


def floor(name: str) -> int:
    for prefix, f in FLOORS:
        if name == prefix or name.startswith(prefix + "."):
            return f
    raise AssertionError(name)


def modules():
    files = []
    for d, _, names in os.walk(ROOT, followlinks=True):      # the folders are symlinks
        files += [Path(d) / n for n in names if n.endswith(".py")]
    for path in sorted(files):
        rel = path.relative_to(ROOT).with_suffix("")
        parts = ["vio", *rel.parts]
        if parts[-1] == "__init__":
            parts = parts[:-1]
        yield ".".join(parts), path


def imports(name: str, path: Path):
    """Every vio.* module name imported anywhere in the file (relative imports resolved)."""
    is_pkg = path.name == "__init__.py"
    pkg = name if is_pkg else name.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name == "vio" or a.name.startswith("vio."):
                    yield a.name, node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod == "vio" or mod.startswith("vio."):
                if mod == "vio" or node.module is None:   # from vio / . import x: x is a module
                    for a in node.names:
                        yield f"{mod}.{a.name}", node.lineno
                else:
                    yield mod, node.lineno


def test_no_module_imports_a_higher_floor():
    mods = list(modules())
    assert len(mods) > 60
    bad = []
    for name, path in mods:
        for target, line in imports(name, path):
            if floor(target) > floor(name):
                bad.append(f"{path.relative_to(ROOT)}:{line}: {name} (floor {floor(name)}) "
                           f"imports {target} (floor {floor(target)})")
    assert not bad, "\n".join(bad)


def test_the_checker_sees_an_upward_import(tmp_path):
    # the test above can fail: a function-level import of the estimator from a factor is found
    f = tmp_path / "bad.py"
    f.write_text("def g():\n    from vio.pipeline import run_sequence\n    from . import imu\n")
    found = list(imports("vio.factors.bad", f))
    assert ("vio.pipeline", 2) in found and ("vio.factors.imu", 3) in found
    assert floor("vio.pipeline") > floor("vio.factors.bad")
