"""Configuration files (YAML, imported as ``vio.configs``): every option is documented in
place with its unit (see default.yaml). ``load_config(path_or_none, overrides)`` returns a
plain nested dict: the defaults, overlaid by a user file, overlaid by CLI overrides."""
from __future__ import annotations

import copy
from pathlib import Path

import yaml

from vio.errors import VioError

DEFAULT_PATH = Path(__file__).with_name("default.yaml")


def merge(base: dict, over: dict, where: str) -> dict:
    """Overlay `over` on `base` in place (nested dicts merged); an unknown key is a VioError
    naming where it came from."""
    for k, v in over.items():
        if k not in base:
            raise VioError(f"{where}: unknown option {k!r} (known: {', '.join(sorted(base))})")
        if isinstance(base[k], dict) and isinstance(v, dict):
            merge(base[k], v, f"{where}.{k}")
        else:
            base[k] = v
    return base


def load_config(path: str | Path | dict | None = None, overrides: dict | None = None) -> dict:
    """path: a YAML file overlaid on the defaults, or a dict (overlaid the same way: every
    key checked, missing ones taken from default.yaml)."""
    with open(DEFAULT_PATH) as f:
        cfg = yaml.safe_load(f)
    if isinstance(path, dict):
        merge(cfg, copy.deepcopy(path), "config")
    elif path is not None:
        p = Path(path)
        if not p.is_file():
            raise VioError(f"config file {p} does not exist")
        try:
            with open(p) as f:
                user = yaml.safe_load(f) or {}
        except yaml.YAMLError as exc:
            raise VioError(f"{p}: not valid YAML: {exc}") from None
        merge(cfg, user, str(p))
    if overrides:
        merge(cfg, copy.deepcopy(overrides), "override")
    return cfg
