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


# ---------------------------------------------------------------- every builder goes through load_config
@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory):
    from vio.datasets.sim import simulate
    return simulate(route="slalom", duration=1.0, seed=0).write(tmp_path_factory.mktemp("cfg") / "seq")


def test_a_config_dict_with_a_misspelt_key_is_refused_by_run_sequence(seq_dir, tmp_path):
    from vio.pipeline import run_sequence
    with pytest.raises(VioError, match=r"unknown option 'kf_parallax'"):
        run_sequence(seq_dir, tmp_path / "run", config={"window": {"kf_parallax": 5.0}}, progress=False)


def test_run_sequence_frontend_section_is_checked(seq_dir, tmp_path):
    # `frontend` is both the choice of input (tracks | klt) and a config section: a dict is
    # the section, merged with its keys checked (it was silently taken for the choice)
    from vio.pipeline import run_sequence
    with pytest.raises(VioError, match=r"unknown option 'max_feature'"):
        run_sequence(seq_dir, tmp_path / "run", progress=False, frontend={"max_feature": 80})
    with pytest.raises(VioError, match=r"frontend must be one of tracks, klt, not 'kl'"):
        run_sequence(seq_dir, tmp_path / "run", progress=False, frontend="kl")


def test_sweep_refuses_an_unknown_key_before_any_cell(tmp_path):
    from vio.eval.sweep import run_sweep
    with pytest.raises(VioError, match=r"unknown option 'sise'"):
        run_sweep([], tmp_path / "sweep", config={"window": {"sise": 3}}, progress=False)


def test_compare_refuses_an_unknown_key_before_running(seq_dir, tmp_path):
    from vio.eval.compare import compare
    ran = []
    with pytest.raises(VioError, match=r"unknown option 'sise'"):
        compare(seq_dir, tmp_path / "cmp", config={"window": {"sise": 3}},
                run_fn=lambda *a, **k: ran.append(a) or {}, plots=False)
    assert not ran


# ---------------------------------------------------------------- no second default in code
def test_the_front_end_takes_its_defaults_from_default_yaml(tmp_path, monkeypatch):
    import vio.configs.loader as loader
    from vio.frontend import frontend_config
    y = tmp_path / "default.yaml"
    y.write_text(DEFAULT_PATH.read_text().replace("max_features: 150", "max_features: 77"))
    monkeypatch.setattr(loader, "DEFAULT_PATH", y)
    assert frontend_config(None)["max_features"] == 77
    assert frontend_config({"border_px": 5})["max_features"] == 77


def test_config_values_are_not_repeated_as_function_defaults():
    import inspect
    from vio import preprocess
    from vio.init import static_init
    for fn in (preprocess.find_bursts, preprocess.backdate_imu_bursts, preprocess.restamp_frames):
        assert inspect.signature(fn).parameters["gap_ratio"].default is inspect.Parameter.empty, fn.__name__
    # init.image_still_px is the caller's (None: no image test without a threshold)
    assert inspect.signature(static_init).parameters["image_still_px"].default is None
