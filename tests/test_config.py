"""Configuration in one place: every default in configs/default.yaml, a dict or a file
overlaid on it, unknown keys refused whichever way they come in, and no option in the yaml
that the code never reads."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from vio.configs.loader import DEFAULT_PATH, load_config
from vio.errors import VioError

ROOT = Path(__file__).resolve().parents[1]


def test_a_dict_config_is_overlaid_on_the_defaults():
    cfg = load_config({"window": {"size": 7}})
    assert cfg["window"]["size"] == 7
    assert cfg["window"]["kf_parallax_px"] == load_config(None)["window"]["kf_parallax_px"]
    assert "td" in cfg and "init" in cfg


@pytest.mark.parametrize("how", ["dict", "file", "override"])
def test_unknown_keys_are_refused(tmp_path, how):
    bad = {"window": {"sise": 7}}
    with pytest.raises(VioError, match=r"unknown option 'sise'"):
        if how == "dict":
            load_config(bad)
        elif how == "file":
            p = tmp_path / "c.yaml"
            p.write_text("window:\n  sise: 7\n")
            load_config(p)
        else:
            load_config(None, overrides=bad)


def test_run_overrides_refuse_unknown_keys(tmp_path):
    from vio.pipeline import run_sequence
    from vio.datasets.sim import simulate
    d = simulate(route="slalom", duration=1.0, seed=0).write(tmp_path / "seq")
    with pytest.raises(VioError, match=r"unknown option 'sise'"):
        run_sequence(d, tmp_path / "run", progress=False, window={"sise": 3})


def _leaves(d: dict, prefix=()):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _leaves(v, prefix + (k,))
        else:
            yield prefix + (k,)


def test_every_option_in_the_yaml_is_read_by_the_code():
    code = "\n".join(p.read_text() for folder in ("vio", "factors", "calib", "datasets", "eval")
                     for p in (ROOT / folder).rglob("*.py"))
    unread = [".".join(k) for k in _leaves(load_config(None))
              if not re.search(r"""["']%s["']""" % re.escape(k[-1]), code)]
    assert not unread, f"options in {DEFAULT_PATH.name} that no code reads: {unread}"
