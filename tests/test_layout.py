"""The import layout (pyproject.toml): one name, `vio`, whose subpackages are the design's
top-level folders reached through symlinks in vio/. What must hold:
- a process never mixes two checkouts: with another checkout as the current directory,
  `vio` and every `vio.<folder>` come from that checkout, all of them;
- from a checkout's root, `import datasets` finds a user's installed `datasets` (Hugging
  Face's), not this project's folder;
- every module of every folder imports under its `vio.` name.
"""
from __future__ import annotations

import importlib
import os
import pkgutil
import shutil
import subprocess
import sys
from pathlib import Path

import vio

ROOT = Path(vio.__file__).resolve().parent.parent
FOLDERS = ("factors", "calib", "datasets", "eval", "configs")


def _python(cwd: Path, code: str, pythonpath: str | None = None) -> str:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    r = subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return r.stdout.strip()


def test_every_folder_is_a_vio_subpackage_through_a_symlink():
    for d in FOLDERS:
        link = ROOT / "vio" / d
        assert link.is_symlink() and os.readlink(link) == f"../{d}", d
        # no __init__.py at the top level: a bare folder never shadows an installed package
        assert not (ROOT / d / "__init__.py").exists(), d


def test_every_module_imports_under_its_vio_name():
    names = []
    for d in FOLDERS:
        pkg = importlib.import_module(f"vio.{d}")
        for m in pkgutil.walk_packages(pkg.__path__, f"vio.{d}."):
            names.append(m.name)
    assert len(names) > 40
    for n in names:
        mod = importlib.import_module(n)
        # the file is the folder's own, inside this checkout
        assert Path(mod.__file__).resolve().is_relative_to(ROOT), n


def test_one_process_never_mixes_two_checkouts(tmp_path):
    other = tmp_path / "other_checkout"
    for d in ("vio",) + FOLDERS:
        shutil.copytree(ROOT / d, other / d, symlinks=True,
                        ignore=shutil.ignore_patterns("__pycache__"))
    code = ("import vio, vio.eval.metrics, vio.factors.imu, vio.datasets.io, vio.calib.camrot, "
            "vio.configs.loader as c; "
            "print('\\n'.join(m.__file__ for m in (vio, vio.eval.metrics, vio.factors.imu, "
            "vio.datasets.io, vio.calib.camrot, c)))")
    files = _python(other, code).splitlines()
    assert len(files) == 6
    for f in files:           # all from the current directory's checkout, none from ROOT
        assert Path(f).resolve().is_relative_to(other.resolve()), files
    # and from elsewhere, all from the installed one
    files = _python(tmp_path, code).splitlines()
    for f in files:
        assert Path(f).resolve().is_relative_to(ROOT), files


def test_a_users_datasets_package_wins_from_the_repository_root(tmp_path):
    site = tmp_path / "site"
    (site / "datasets").mkdir(parents=True)
    (site / "datasets" / "__init__.py").write_text("WHO = 'hugging face'\n")
    out = _python(ROOT, "import datasets; print(datasets.WHO)", pythonpath=str(site))
    assert out == "hugging face"
