"""`vio sweep` on a tiny fake grid with an in-process dask cluster: rows stream to
results.jsonl, a rerun skips finished cells (and retries failed ones), the aggregate fits
ATE against speed per mode and recovers the injected 12 ms for td fixed at 0 and ~0 online."""
import json
import threading

import pytest

import vio.eval.cli_eval as CE
from vio.eval import sweep as S
from test_eval_synth import fake_load_sequence, fake_run_sequence, fake_simulate

from dask import distributed  # noqa: E402  (a declared dependency: missing must fail)

CALLS = []
_lock = threading.Lock()


def counting_run(source, out_dir, **kw):
    with _lock:
        CALLS.append(str(out_dir))
    return fake_run_sequence(source, out_dir, **kw)


def flaky_run(source, out_dir, **kw):
    if "v4" in str(out_dir) and "online" in str(out_dir):
        raise RuntimeError("estimator diverged")
    return counting_run(source, out_dir, **kw)


@pytest.fixture(scope="module")
def client():
    c = distributed.Client(processes=False, n_workers=1, threads_per_worker=2, dashboard_address=None)
    yield c
    c.close()


def test_make_grid():
    cells = S.make_grid(["slalom", "loop"], [0.8, 1.4], [-12.0, 0.0], ["fixed", "online"], seeds=[0, 1])
    assert len(cells) == 2 * 2 * 2 * 2 * 2 and len({c["cell"] for c in cells}) == len(cells)
    c = cells[0]
    assert c["cell"] == "slalom_v0p8_tdm12_s0/fixed" and S.sim_effects(c) == ["time_offset:td_ms=-12"]
    assert S.sim_effects(dict(c, td_ms=0.0)) == []
    with pytest.raises(Exception, match="fixed or online"):
        S.make_grid(["slalom"], [1.0], [0.0], ["sometimes"])


def test_sweep_streams_resumes_and_regresses(tmp_path, client, monkeypatch):
    monkeypatch.setattr(CE, "_load_sequence", fake_load_sequence)
    cells = S.make_grid(["slalom"], [1.0, 2.0, 4.0], [-12.0], ["fixed", "online"], duration=10.0)
    CALLS.clear()
    agg = S.run_sweep(cells, tmp_path, client=client, simulate=fake_simulate, run_sequence=flaky_run,
                      run_plots=False, progress=False, echo=lambda *a: None)
    rows = S.read_results(tmp_path / "results.jsonl")
    assert len(rows) == 6 and sum(r["ok"] for r in rows) == 5
    bad = [r for r in rows if not r["ok"]][0]
    assert bad["cell"] == "slalom_v4_tdm12_s0/online" and "diverged" in bad["error"]
    assert agg["n_failed"] == 1 and len(CALLS) == 5
    # the three sequences were simulated once each and shared by both modes
    assert sorted(p.name for p in (tmp_path / "seqs").glob("*.done")) == [
        "slalom_v1_tdm12_s0.done", "slalom_v2_tdm12_s0.done", "slalom_v4_tdm12_s0.done"]

    # rerun: only the failed cell runs again; add a torn line as an interrupted write leaves it
    with open(tmp_path / "results.jsonl", "a") as fh:
        fh.write('{"cell": "slalom_v1_tdm12_s0/fix')
    CALLS.clear()
    agg = S.run_sweep(cells, tmp_path, client=client, simulate=fake_simulate, run_sequence=counting_run,
                      run_plots=False, progress=False, echo=lambda *a: None)
    assert CALLS == [str(tmp_path / "runs" / "slalom_v4_tdm12_s0" / "online")]
    assert agg["n_failed"] == 0 and agg["n_runs"] == 6

    g = {x["mode"]: x for x in agg["groups"]}
    fx, on = g["fixed"]["fit_ate_mean"], g["online"]["fit_ate_mean"]
    assert g["fixed"]["n_runs"] == 3 and fx["n_segments"] == 3
    # fake runs lag the truth by the whole 12 ms when td is fixed at 0; alignment absorbs a bit
    assert 0.009 < fx["slope_s"] < 0.013 and fx["r2"] > 0.95
    assert abs(on["slope_s"]) < 0.001
    assert "slope" in agg["table"] and "camera stamps are" in agg["table"]
    on_disk = json.loads((tmp_path / "sweep.json").read_text())
    assert on_disk["groups"][0]["fit_ate_mean"]["slope_s"] == pytest.approx(fx["slope_s"])
    assert (tmp_path / "sweep.png").stat().st_size > 20_000

    # everything done: a third run submits nothing
    CALLS.clear()
    S.run_sweep(cells, tmp_path, client=client, simulate=fake_simulate, run_sequence=counting_run,
                run_plots=False, progress=False, echo=lambda *a: None)
    assert CALLS == []
