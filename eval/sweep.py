"""`vio sweep`: the fleet question. Many runs over a grid (routes x speeds x injected td x td
modes x seeds), run in parallel on dask.distributed (a LocalCluster of worker processes by
default, `--scheduler ADDRESS` to use an existing cluster whose workers see the same file
system and have this project installed), aggregated into one table and one error-vs-speed
figure across runs, the way a fleet database is regressed: per (route, injected td, mode) the
least-squares line ATE_mean = m * v + b over the runs' mean ground-truth speeds; m is a time.

Layout of DIR:
    DIR/seqs/<route>_v<speed>_td<td>_s<seed>/      simulated sequences (+ .truth.json, .done)
    DIR/runs/<same>/<mode>/                        run directories (with eval.json, figures)
    DIR/results.jsonl                              one JSON line per finished cell, appended as
                                                   each run finishes (as_completed): an
                                                   interrupted sweep keeps its work, and a
                                                   rerun skips every cell already recorded ok
    DIR/sweep.json, DIR/sweep.png                  the aggregate and its figure

Sign convention: t_imu = t_cam + td; td = -12 ms means the camera stamps are 12 ms late.
This module schedules and aggregates; simulation, estimation and metrics live elsewhere.
"""
from __future__ import annotations

import json
import logging
import os
import shutil
import time
import traceback
from pathlib import Path

import numpy as np

from vio.errors import VioError
from vio.datasets.jsonout import jsonable
from vio.eval.metrics import fit_error_vs_speed
from vio.eval.tdreport import td_words

SWEEP_FORMAT = "vio-sweep/1"


# --------------------------------------------------------------------------- the grid
def _fmt(x: float) -> str:
    return f"{x:g}".replace("-", "m").replace(".", "p")


def make_grid(routes, speeds, td_ms, modes, seeds=(0,), duration: float = 30.0, td_init_ms: float = 0.0,
              effects=()) -> list[dict]:
    """One dict per cell. 'seq' names the simulated sequence shared by the modes of a cell."""
    for m in modes:
        if m not in ("fixed", "online"):
            raise VioError(f"td mode must be fixed or online, not {m!r}")
    cells = []
    for route in routes:
        for v in speeds:
            if v <= 0:
                raise VioError(f"speeds must be positive, got {v} m/s")
            for td in td_ms:
                for seed in seeds:
                    seq = f"{route}_v{_fmt(v)}_td{_fmt(td)}_s{seed}"
                    for mode in modes:
                        cells.append({"cell": f"{seq}/{mode}", "seq": seq, "route": route, "speed_mps": float(v),
                                      "td_ms": float(td), "seed": int(seed), "mode": mode,
                                      "duration_s": float(duration), "td_init_ms": float(td_init_ms),
                                      "effects": list(effects)})
    return cells


def sim_effects(cell: dict) -> list[str]:
    eff = list(cell.get("effects") or [])
    if cell["td_ms"] != 0.0:
        eff = [f"time_offset:td_ms={cell['td_ms']:g}"] + eff
    return eff


# --------------------------------------------------------------------------- the tasks (run on workers)
def simulate_task(cell: dict, seq_dir: str, simulate=None) -> str:
    """Simulate the cell's sequence unless a complete one is already there (marked by
    <seq_dir>.done, written last)."""
    seq_dir = Path(seq_dir)
    done = seq_dir.parent / (seq_dir.name + ".done")
    if done.is_file() and seq_dir.exists():
        return str(seq_dir)
    if seq_dir.exists():                      # a half-written sequence from an interrupted sweep
        shutil.rmtree(seq_dir)
    if simulate is None:
        from vio.datasets.sim.core import simulate
    sim = simulate(route=cell["route"], speed=cell["speed_mps"], duration=cell["duration_s"], seed=cell["seed"],
                   effects=sim_effects(cell))
    sim.write(seq_dir)
    done.write_text(json.dumps({k: cell[k] for k in ("route", "speed_mps", "td_ms", "seed", "duration_s")}) + "\n")
    return str(seq_dir)


def run_task(cell: dict, seq_dir: str, run_dir: str, config=None, run_sequence=None, plots: bool = True,
             segment_s: float = 2.0) -> dict:
    """Run the estimator on the cell's sequence and evaluate it; returns the results row."""
    from vio.eval.cli_eval import evaluate_run
    from vio.eval.compare import read_truth, row_from_eval
    if run_sequence is None:
        raise VioError("a sweep cell needs the estimator's runner (run_sequence)")
    run = run_sequence
    t0 = time.time()
    # no per-frame progress bars from the workers (the sweep has its own)
    summary = run(str(seq_dir), str(run_dir), config=config, td_mode=cell["mode"], td_init_ms=cell["td_init_ms"],
                  progress=False) or {}
    ev = evaluate_run(run_dir, seq_dir, plots=plots, segment_s=segment_s)
    ev.pop("_evaluation", None)
    row = dict(cell)
    row.update(row_from_eval(cell["mode"], summary, ev))
    truth = read_truth(seq_dir) or {}
    row.update({"ok": True, "td_true_s": truth.get("td_true_s"), "seq_dir": str(seq_dir), "run_dir": str(run_dir),
                "task_wall_s": time.time() - t0, "worker_pid": os.getpid()})
    return row


# --------------------------------------------------------------------------- results on disk
def read_results(path: Path) -> list[dict]:
    """All rows of results.jsonl; a torn last line (interrupted write) is ignored."""
    rows = []
    if not path.is_file():
        return rows
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def _end_line(path: Path) -> None:
    """An interrupted write can leave a torn last line; start the next row on a fresh line."""
    if path.is_file() and path.stat().st_size:
        with open(path, "rb+") as fh:
            fh.seek(-1, os.SEEK_END)
            if fh.read(1) != b"\n":
                fh.write(b"\n")


def _append(path: Path, row: dict) -> None:
    with open(path, "a", encoding="utf-8") as fh:
        fh.write(json.dumps(jsonable(row)) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def latest_ok(rows: list[dict]) -> dict:
    """cell id -> its last successful row."""
    out = {}
    for r in rows:
        if r.get("ok"):
            out[r["cell"]] = r
    return out


# --------------------------------------------------------------------------- scheduling
def _client(scheduler: str | None, workers: int):
    from dask.distributed import Client, LocalCluster
    if scheduler:
        return Client(scheduler), None
    cluster = LocalCluster(n_workers=int(workers), threads_per_worker=1, processes=True,
                           dashboard_address=None, silence_logs=logging.WARNING)
    return Client(cluster), cluster


def run_sweep(cells: list[dict], out_dir, *, client=None, scheduler: str | None = None, workers: int = 2,
              config=None, simulate=None, run_sequence=None, run_plots: bool = True, segment_s: float = 2.0,
              progress: bool = True, echo=print) -> dict:
    """Run every cell not yet recorded ok in out_dir/results.jsonl, streaming each finished
    row to it; then aggregate everything recorded into sweep.json / sweep.png.
    run_sequence is the estimator's runner (vio.pipeline.run_sequence, passed down by the
    CLI: evaluation never imports the estimator); simulate replaces the simulator (tests).
    Both must be importable module-level callables when the workers are processes. config (a YAML path or
    a dict) is checked here, before any worker starts: an unknown key is refused once, not
    in every cell."""
    if config is not None:
        from vio.configs.loader import load_config
        load_config(config)
    from dask.distributed import as_completed
    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    res_path = out_dir / "results.jsonl"
    done = latest_ok(read_results(res_path))
    _end_line(res_path)
    todo = [c for c in cells if c["cell"] not in done]
    if len(todo) < len(cells):
        echo(f"sweep: {len(cells) - len(todo)} of {len(cells)} cells already done in {res_path}; running {len(todo)}")
    if todo and run_sequence is None:
        raise VioError("the sweep needs the estimator's runner: pass run_sequence=vio.pipeline.run_sequence")
    own = None
    if todo:
        if client is None:
            client, own = _client(scheduler, workers)
        try:
            seq_futs, run_futs, cell_of = {}, [], {}
            for c in todo:
                sd = str(out_dir / "seqs" / c["seq"])
                if c["seq"] not in seq_futs:
                    seq_futs[c["seq"]] = client.submit(simulate_task, c, sd, simulate, key=f"sim-{c['seq']}-{time.time_ns()}")
                rd = str(out_dir / "runs" / c["seq"] / c["mode"])
                f = client.submit(run_task, c, seq_futs[c["seq"]], rd, config, run_sequence, run_plots, segment_s,
                                  key=f"run-{c['cell'].replace('/', '-')}-{time.time_ns()}")
                run_futs.append(f)
                cell_of[f.key] = c
            bar = None
            if progress:
                from tqdm import tqdm
                bar = tqdm(total=len(run_futs), desc="sweep", unit="run")
            for fut in as_completed(run_futs):
                c = cell_of[fut.key]
                try:
                    row = fut.result()
                except Exception as err:   # one failed cell must not lose the others
                    tb = "".join(traceback.format_exception(err)[-6:])
                    row = dict(c, ok=False, error=f"{type(err).__name__}: {err}", traceback=tb)
                _append(res_path, row)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix_str(f"{c['cell']} {'ok' if row.get('ok') else 'FAILED'}")
            if bar is not None:
                bar.close()
        finally:
            if own is not None:
                client.close()
                own.close()
    rows_all = read_results(res_path)
    ok = latest_ok(rows_all)
    wanted = {c["cell"] for c in cells}
    rows = [ok[k] for k in sorted(ok) if k in wanted]
    failed = [r for r in rows_all if not r.get("ok") and r["cell"] in wanted and r["cell"] not in ok]
    agg = aggregate(rows)
    agg["n_cells"] = len(cells)
    agg["n_failed"] = len({r["cell"] for r in failed})
    agg["failed"] = [{"cell": r["cell"], "error": r.get("error")} for r in failed]
    agg["table"] = format_table(agg, rows)
    if agg["groups"]:
        from vio.eval import plots as P
        P.plot_sweep([(g["label"], g["speed_mean_mps"], g["ate_mean_m"], g["fit_ate_mean"]) for g in agg["groups"]],
                     out_dir / "sweep.png")
        agg["figure"] = "sweep.png"
    (out_dir / "sweep.json").write_text(json.dumps(jsonable(agg), indent=2) + "\n")
    return agg


# --------------------------------------------------------------------------- aggregation
def aggregate(rows: list[dict]) -> dict:
    """Per (route, injected td, td mode, td init): the runs' mean GT speed against their mean
    and RMSE aligned position error, with the least-squares line through each."""
    groups = {}
    for r in rows:
        k = (r["route"], r["td_ms"], r["mode"], r.get("td_init_ms", 0.0))
        groups.setdefault(k, []).append(r)
    out = []
    for (route, td, mode, init), rs in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1], kv[0][2] != "fixed", kv[0][3])):
        rs = sorted(rs, key=lambda r: r["speed_mps"])
        v = np.array([r.get("speed_mean_mps") or r["speed_mps"] for r in rs], float)
        em = np.array([r["ate_mean_m"] for r in rs], float)
        er = np.array([r["ate_rmse_m"] for r in rs], float)
        tdf = [r.get("td_final_s") for r in rs]
        lags = [r.get("pose_lag_s") for r in rs]
        label = f"{route}, injected td {td:+g} ms, td {mode}" + (f" (from {init:+g} ms)" if mode == "online" else f" at {init:+g} ms")
        out.append({"label": label, "route": route, "td_ms": td, "mode": mode, "td_init_ms": init, "n_runs": len(rs),
                    "speed_cmd_mps": [r["speed_mps"] for r in rs], "speed_mean_mps": v.tolist(),
                    "ate_mean_m": em.tolist(), "ate_rmse_m": er.tolist(), "td_final_s": tdf, "pose_lag_s": lags,
                    "fit_ate_mean": fit_error_vs_speed(v, em), "fit_ate_rmse": fit_error_vs_speed(v, er)})
    return {"format": SWEEP_FORMAT, "groups": out, "n_runs": len(rows)}


def _ms(x, scale=1e3, fmt="{:.2f}"):
    return "-" if x is None else fmt.format(x * scale)


def format_table(agg: dict, rows: list[dict]) -> str:
    h = f"{'route':10s} {'v cmd':>6s} {'v mean':>7s} {'td inj':>7s} {'mode':>7s} {'ATE rmse':>9s} {'ATE mean':>9s} {'td final':>9s} {'pose lag':>9s} {'slope run':>9s} {'wall':>7s}"
    u = f"{'':10s} {'[m/s]':>6s} {'[m/s]':>7s} {'[ms]':>7s} {'':>7s} {'[mm]':>9s} {'[mm]':>9s} {'[ms]':>9s} {'[ms]':>9s} {'[ms]':>9s} {'[s]':>7s}"
    lines = ["sweep: one row per run", h, u, "-" * len(h)]
    for r in sorted(rows, key=lambda r: (r["route"], r["td_ms"], r["mode"] != "fixed", r["speed_mps"], r["seed"])):
        lines.append(f"{r['route']:10s} {r['speed_mps']:6.2f} {_ms(r.get('speed_mean_mps'), 1):>7s} {r['td_ms']:+7.1f} "
                     f"{r['mode']:>7s} {_ms(r.get('ate_rmse_m')):>9s} {_ms(r.get('ate_mean_m')):>9s} "
                     f"{_ms(r.get('td_final_s'), 1e3, '{:+.2f}'):>9s} {_ms(r.get('pose_lag_s'), 1e3, '{:+.2f}'):>9s} {_ms(r.get('evs_slope_s')):>9s} {_ms(r.get('wall_time_s'), 1, '{:.1f}'):>7s}")
    lines += ["", "sweep: ATE mean = m * v + b across runs (m is a time offset)"]
    for g in agg["groups"]:
        f = g["fit_ate_mean"]
        if f.get("slope_s") is None:
            lines.append(f"  {g['label']}: no fit ({f.get('reason')})")
        else:
            tds = [x for x in g["td_final_s"] if x is not None]
            tdw = f"; final {td_words(float(np.mean(tds)))} (mean over runs)" if tds else ""
            lines.append(f"  {g['label']}: slope {f['slope_s'] * 1e3:.2f} ms, intercept {f['intercept_m'] * 1e3:.2f} mm, "
                         f"r2 {f['r2']:.3f}, {g['n_runs']} runs{tdw}")
    lines.append("Sign convention: t_imu = t_cam + td; a negative td means the camera stamps are late.")
    lines.append("pose lag: the shift that best explains a run's error, estimate(t) ~ truth(t - lag); slope run: "
                 "that run's own per-segment error-vs-speed slope.")
    return "\n".join(lines)


# --------------------------------------------------------------------------- CLI
def _list(s: str, typ=float, what="value"):
    try:
        return [typ(x) for x in s.split(",") if x.strip()]
    except ValueError:
        raise VioError(f"expected a comma-separated list of {what}s, got {s!r}") from None


def add_arguments(p) -> None:
    p.add_argument("--routes", default="slalom", help="comma list of simulator routes (default slalom)")
    p.add_argument("--speeds", default="0.8,1.4,2.2,3.4,5.0", help="comma list of speeds [m/s]")
    p.add_argument("--td-ms", default="-12", help="comma list of injected td [ms] (t_imu = t_cam + td; -12 = camera 12 ms late)")
    p.add_argument("--modes", default="fixed,online", help="comma list of td modes: fixed, online")
    p.add_argument("--td-init-ms", type=float, default=0.0, help="td of fixed runs / start of online runs [ms] (default 0)")
    p.add_argument("--seeds", default="0", help="comma list of simulator seeds (default 0)")
    p.add_argument("--duration", type=float, default=30.0, help="sequence duration [s] (default 30)")
    p.add_argument("--effect", dest="effects", action="append", default=[], metavar="NAME:k=v",
                   help="extra simulator effect for every sequence (repeatable)")
    p.add_argument("--config", default=None, help="estimator config YAML")
    p.add_argument("--out", default="sweep_out", help="output folder (default sweep_out); rerunning resumes it")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="dask scheduler address (tcp://host:8786); default: a LocalCluster of worker processes")
    p.add_argument("--workers", type=int, default=2, help="LocalCluster worker processes (default 2)")
    p.add_argument("--no-run-plots", action="store_true", help="skip the per-run figures (the sweep figure is kept)")


NEEDS_RUNNER = True      # vio.cli passes run_sequence


def main(args, run_sequence=None) -> int:
    cells = make_grid(_list(args.routes, str, "name"), _list(args.speeds), _list(args.td_ms), _list(args.modes, str, "mode"),
                      _list(args.seeds, int, "integer"), args.duration, args.td_init_ms, args.effects)
    agg = run_sweep(cells, args.out, scheduler=args.scheduler, workers=args.workers, config=args.config,
                    run_plots=not args.no_run_plots, run_sequence=run_sequence)
    print(agg["table"])
    if agg["n_failed"]:
        print(f"{agg['n_failed']} cells failed (see {Path(args.out) / 'results.jsonl'}); rerun to retry them")
    print(f"wrote {Path(args.out) / 'sweep.json'}" + (f" and {Path(args.out) / 'sweep.png'}" if agg.get("figure") else ""))
    return 0 if not agg["n_failed"] else 1
