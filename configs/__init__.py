"""Configuration files (YAML, imported as ``vio_configs``): every option is documented in
place with its unit (see default.yaml). ``load_config(path_or_none, overrides)`` returns a
plain nested dict: the defaults, overlaid by a user file, overlaid by CLI overrides."""
from __future__ import annotations

import copy
from pathlib import Path

import yaml

from vio_datasets.errors import VioError

DEFAULT_PATH = Path(__file__).with_name("default.yaml")


def _merge(base: dict, over: dict, where: str) -> dict:
    for k, v in over.items():
        if k not in base:
            raise VioError(f"{where}: unknown option {k!r} (known: {', '.join(sorted(base))})")
        if isinstance(base[k], dict) and isinstance(v, dict):
            _merge(base[k], v, f"{where}.{k}")
        else:
            base[k] = v
    return base


def load_config(path: str | Path | None = None, overrides: dict | None = None) -> dict:
    with open(DEFAULT_PATH) as f:
        cfg = yaml.safe_load(f)
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise VioError(f"config file {p} does not exist")
        try:
            with open(p) as f:
                user = yaml.safe_load(f) or {}
        except yaml.YAMLError as exc:
            raise VioError(f"{p}: not valid YAML: {exc}") from None
        _merge(cfg, user, str(p))
    if overrides:
        _merge(cfg, copy.deepcopy(overrides), "override")
    return cfg
