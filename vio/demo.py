"""The built-in default job: simulate a short sequence with a HIDDEN timing effect, run VIO
with td estimated online, evaluate against ground truth, diagnose the missing effect, then
rerun with the suggested fix and show the error fall. Prints where every output is.

Default: slalom at 3.4 m/s for 20 s whose camera driver stamps frames at exposure START
(plus 2 ms latency) under auto-exposure, so td moves with exposure time (the `exposure`
effect). Nothing here is hard-coded about the answer: the diagnosis must find it.
"""
from __future__ import annotations

import json
import shlex
from pathlib import Path

from vio.datasets.timefmt import td_words


def add_arguments(p):
    p.add_argument("--out", default="demo_out", help="output folder (default: demo_out)")
    p.add_argument("--route", default="slalom")
    p.add_argument("--speed", type=float, default=3.4, help="[m/s]")
    p.add_argument("--duration", type=float, default=20.0, help="[s]")
    p.add_argument("--effect", action="append", default=None,
                   help="hidden effect(s) NAME:param=value (default: exposure:latency_ms=2)")
    p.add_argument("--seed", type=int, default=7)


def _vio(argv: list[str]) -> int:
    from .cli import main
    print("\n$ vio " + " ".join(shlex.quote(a) for a in argv), flush=True)
    return main(argv)


def main(args) -> int:
    from vio.errors import VioError
    from vio.datasets.sim import simulate

    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    effects = args.effect or ["exposure:latency_ms=2"]
    seq = out / "seq"
    print(f"[1/5] simulating {args.route} at {args.speed} m/s for {args.duration} s with a hidden effect "
          f"(the truth is kept in {seq}.truth.json, not shown to the estimator)")
    sim = simulate(route=args.route, speed=args.speed, duration=args.duration, seed=args.seed,
                   effects=effects, exposure="auto")
    sim.write(seq)
    run = out / "run"
    print("[2/5] running VIO with td estimated online")
    if _vio(["run", str(seq), "--out", str(run), "--td", "online"]) != 0:
        return 1
    print("[3/5] evaluating against ground truth")
    if _vio(["eval", str(run)]) != 0:
        return 1
    print("[4/5] diagnosing which timing effect the model is missing")
    rc = _vio(["diagnose", str(run)])
    diag_path = run / "diagnosis.json"
    if rc not in (0, 3) or not diag_path.exists():
        raise VioError("diagnosis failed")
    diag = json.loads(diag_path.read_text())
    findings = diag.get("findings", [])
    fix = next((f.get("fix") for f in findings if f.get("fix") and f.get("confidence", 0) > 0.5), None)
    result = {"hidden_effects": effects, "run": str(run)}
    if fix:
        print(f"[5/5] applying the top finding's fix: {fix}")
        argv = shlex.split(fix)
        if argv and argv[0] == "vio":
            argv = argv[1:]
        if _vio(argv + ["--no-progress"]) != 0:
            return 1
        fixed_run = Path(argv[argv.index("--out") + 1])
        _vio(["eval", str(fixed_run)])
        e0 = json.loads((run / "eval.json").read_text())
        e1 = json.loads((fixed_run / "eval.json").read_text())
        s1 = json.loads((fixed_run / "summary.json").read_text())
        print("\n=== demo result ===")
        print(f"hidden effect(s): {', '.join(effects)}")
        print(f"top finding: {findings[0]['effect']} (confidence {findings[0]['confidence']:.2f})")
        print(f"ATE before the fix {e0['ate_rmse_m'] * 100:.2f} cm -> after {e1['ate_rmse_m'] * 100:.2f} cm")
        print(f"after the fix: {td_words(s1['td_final_s'], s1['td_sigma_s'])}")
        from .run import theta_lines
        for line in theta_lines(s1, prefix="  estimated "):
            print(line)
        result.update(fixed_run=str(fixed_run), ate_before_m=e0["ate_rmse_m"], ate_after_m=e1["ate_rmse_m"],
                      top_finding=findings[0]["effect"])
    else:
        print("[5/5] no finding above 0.5: the model explains the measurements")
    print(f"\noutputs: sequence {seq}\n         run {run} (trajectory.tum, td.csv, summary.json, eval.json, "
          f"diagnosis.json, *.png, vio.mcap)")
    (out / "demo.json").write_text(json.dumps(result, indent=2))
    return 0
