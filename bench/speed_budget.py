"""Speed budget (issue 14): where the CPU of a `vio run` goes, against a real-time-per-CPU-second
goal.

For one sequence (default: OpenVINS's 170 s simulated sequence from ../shared/benchmarks, goal
8.9x, OpenVINS's own figure on it; or --sim "ARGS" for a `vio simulate` one, goal 4x) it prints:

- the fixed cost of a run: the CPU of importing what `vio run` imports, and of the whole run
  of a 3 s simulated sequence (the imports, the compiled kernels' cache, reading, writing);
- the whole run's CPU and its data seconds per CPU-second, against the goal's CPU budget
  (data seconds / goal);
- from a second run under cProfile: the share of its time in compiled code (the numba
  kernels, GTSAM, OpenCV, numpy's and Python's C functions) and in Python functions, and the
  largest Python functions by their own time. numpy's and scipy's linalg wrappers count as
  compiled (their own time is the LAPACK/BLAS call). A Python function's own time includes
  what its numpy operators (+, @, indexing) and any BLAS routine called directly through
  scipy.linalg.blas compute (cProfile sees no call there: the landmark elimination's syrk
  counts in VisionTerm.eliminate_landmarks), so the Python share is an upper bound on the
  interpreter's, and the list of the largest says how flat the profile is.

CPU = user + sys of the child process (its rusage), OMP_NUM_THREADS=1. Writes
OUT/speed_budget.json and OUT/speed_budget.png (the budget as bars). Nothing asserted. The
machine is shared: compare codes only when run at the same time (one per core), not one
after the other.

    python bench/speed_budget.py [--seq SEQ | --sim "--route slalom --speed 1.4 --duration 60"]
                                 [--goal X] [--out DIR] [--no-profile]
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import pstats
import resource
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
VIO = [sys.executable, "-c", "import sys; from vio.cli import main; sys.argv[0] = 'vio'; sys.exit(main())"]
OPENVINS_GOAL = 8.9          # OpenVINS's real time per CPU-second on its own sequence (README there)
SIM_GOAL = 4.0               # issue 14: a 20 Hz / 150-track sequence
SMALL_SIM = ["--route", "slalom", "--speed", "1.4", "--duration", "3", "--effect", "time_offset:td_ms=-12"]


def child_cpu(cmd: list, **kw) -> tuple[float, subprocess.CompletedProcess]:
    """(user + sys CPU seconds of the child, its result); one child at a time."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    res = subprocess.run(cmd, capture_output=True, text=True, **kw)
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime), res


def checked(cmd: list, what: str) -> float:
    cpu, res = child_cpu(cmd)
    if res.returncode:
        raise SystemExit(f"speed_budget: {what} failed: {(res.stderr.strip().splitlines() or ['?'])[-1]}")
    return cpu


def simulate(args: list, out: Path) -> Path:
    if not out.with_name(out.name + ".truth.json").exists():
        checked(VIO + ["simulate", *args, "--out", str(out), "--force"], "vio simulate")
    return out


def run_cmd(seq: Path, out: Path) -> list:
    return ["run", str(seq), "--td", "online", "--td-init-ms", "0", "--no-progress", "--out", str(out)]


def compiled_code_keys() -> set:
    """(file, first line) of every numba-compiled function of the project: cProfile lists a
    call of one as a Python function, but its time is compiled code."""
    import numba.core.registry as reg
    keys = set()
    for name in ("vio.estimator.kernels", "vio.factors.imu"):
        mod = importlib.import_module(name)
        for obj in vars(mod).values():
            if isinstance(obj, reg.CPUDispatcher):
                code = obj.py_func.__code__
                keys.add((code.co_filename, code.co_firstlineno))
    return keys


def profile_split(prof: Path, top: int = 8) -> dict:
    """Own time in compiled code and in Python functions, and the largest Python functions."""
    st = pstats.Stats(str(prof)).stats
    numba_keys = {(os.path.realpath(f), ln) for f, ln in compiled_code_keys()}
    comp = py = 0.0
    pyf = []
    for (fn, ln, name), v in st.items():
        own = v[2]
        # LAPACK and BLAS through numpy's and scipy's linalg wrappers: their own time is mostly
        # the library call
        lapack = f"{os.sep}linalg{os.sep}" in fn and ("numpy" in fn or "scipy" in fn)
        if fn == "~" or lapack or (os.path.realpath(fn), ln) in numba_keys:
            comp += own
        else:
            py += own
            pyf.append((own, f"{Path(fn).name}:{ln}({name})"))
    total = comp + py
    pyf.sort(reverse=True)
    return {"profiled_s": total, "compiled_s": comp, "python_s": py,
            "python_share": py / total if total else float("nan"),
            "python_functions": len(pyf),
            "largest_python": [{"function": n, "own_s": s, "share": s / total} for s, n in pyf[:top]]}


def plot(path: Path, r: dict):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(9.5, 2.6))
    budget = r["budget_cpu_s"]
    parts = [("fixed, at most (a whole 3 s run)", r["fixed_run_cpu_s"], "#8c8c8c")]
    if r.get("profile"):
        p = r["profile"]
        rest = max(r["run_cpu_s"] - r["fixed_run_cpu_s"], 0.0)
        share = p["python_share"]
        parts += [("the rest: compiled (cProfile's share)", rest * (1 - share), "#4c72b0"),
                  ("the rest: Python functions, at most", rest * share, "#dd8452")]
    else:
        parts += [("the frames", max(r["run_cpu_s"] - r["fixed_run_cpu_s"], 0.0), "#4c72b0")]
    left = 0.0
    for label, w, c in parts:
        ax.barh(["this run"], [w], left=left, color=c, label=f"{label} {w:.1f} s")
        left += w
    ax.barh(["goal"], [budget], color="#55a868", label=f"budget at {r['goal_x']:g}x: {budget:.1f} s")
    ax.set_xlabel("CPU seconds (user + sys, OMP_NUM_THREADS=1)")
    ax.set_title(f"{r['sequence']}: {r['data_s']:.1f} s of data, {r['realtime_per_cpu_s']:.2f}x "
                 f"real time per CPU-second", fontsize=9)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--seq", type=Path, help="a sequence folder")
    g.add_argument("--sim", help="vio simulate arguments (quoted), e.g. "
                                 "\"--route slalom --speed 1.4 --duration 60\"")
    ap.add_argument("--goal", type=float, help=f"real time per CPU-second (default {OPENVINS_GOAL:g} on "
                                               f"OpenVINS's sequence, {SIM_GOAL:g} otherwise)")
    ap.add_argument("--out", type=Path, default=Path(tempfile.gettempdir()) / "speed_budget")
    ap.add_argument("--no-profile", action="store_true", help="skip the cProfile run")
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)

    if a.seq is not None:
        seq, goal = a.seq, a.goal or SIM_GOAL
    elif a.sim:
        seq, goal = simulate(shlex.split(a.sim), a.out / "sim_seq"), a.goal or SIM_GOAL
    else:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from openvins_side_by_side import unpack
        seq, goal = unpack(a.out), a.goal or OPENVINS_GOAL

    imports = checked([sys.executable, "-c", "import vio.run, vio.pipeline"], "the imports")
    small = simulate(SMALL_SIM, a.out / "small_3s")
    fixed = checked(VIO + run_cmd(small, a.out / "small_3s_run"), "vio run (3 s)")
    run = checked(VIO + run_cmd(seq, a.out / "run"), "vio run")
    s = json.loads((a.out / "run" / "summary.json").read_text())
    data_s = float(s["duration_s"])
    r = {"sequence": seq.name, "data_s": data_s, "goal_x": goal, "budget_cpu_s": data_s / goal,
         "imports_cpu_s": imports, "fixed_run_cpu_s": fixed, "run_cpu_s": run,
         "realtime_per_cpu_s": data_s / run, "frames": s["frames"], "omp_num_threads": os.environ["OMP_NUM_THREADS"],
         "cpus": os.cpu_count(), "load": os.getloadavg()[0]}
    if not a.no_profile:
        prof = a.out / "run.prof"
        vio_script = Path(sys.executable).with_name("vio")
        checked([sys.executable, "-m", "cProfile", "-o", str(prof), str(vio_script)]
                + run_cmd(seq, a.out / "run_profiled"), "vio run under cProfile")
        r["profile"] = profile_split(prof)

    print(f"machine {os.uname().machine} ({r['cpus']} CPUs, load {r['load']:.1f}), Python "
          f"{sys.version.split()[0]}, OMP_NUM_THREADS={r['omp_num_threads']}; CPU = user + sys of the child")
    print(f"sequence {seq} ({data_s:.1f} s of data, {r['frames']} frames); goal {goal:g}x: "
          f"a budget of {r['budget_cpu_s']:.1f} CPU-s")
    print(f"  imports of `vio run` alone        {imports:6.2f} CPU-s  ({imports / r['budget_cpu_s']:.0%} of the budget)")
    print(f"  a whole run of a 3 s sequence     {fixed:6.2f} CPU-s  ({fixed / r['budget_cpu_s']:.0%} of the budget)")
    print(f"  this run                          {run:6.2f} CPU-s  = {r['realtime_per_cpu_s']:.2f}x real time per "
          f"CPU-second ({run / r['budget_cpu_s']:.2f} x the budget)")
    if "profile" in r:
        p = r["profile"]
        print(f"  under cProfile ({p['profiled_s']:.1f} s, profiler overhead included): compiled code "
              f"{p['compiled_s']:.1f} s, Python {p['python_s']:.1f} s ({p['python_share']:.0%}, "
              f"{p['python_functions']} functions; their numpy operators and direct BLAS calls count in them)")
        for f in p["largest_python"]:
            print(f"    {f['share']:6.1%}  {f['own_s']:6.2f} s  {f['function']}")
    (a.out / "speed_budget.json").write_text(json.dumps(r, indent=1))
    plot(a.out / "speed_budget.png", r)
    print(f"written: {a.out / 'speed_budget.json'}, {a.out / 'speed_budget.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
