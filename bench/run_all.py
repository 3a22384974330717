"""Run every benchmark in turn (figures printed, nothing asserted). Long: tens of minutes on
a 2-core machine (hours with the memory benchmark's 10-minute run). Each script can also be run alone; see its docstring."""
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).parent
SCRIPTS = ["backend_bench.py", "sweep_slalom.py", "diagnose_bench.py", "frontend_bench.py",
           "init_bench.py", "faults_bench.py", "openvins_side_by_side.py", "memory_bench.py",
           "euroc_v101_gt.py", "nees_bench.py", "td_bound_bench.py", "speed_budget.py"]

if __name__ == "__main__":
    rc = 0
    for s in SCRIPTS:
        p = HERE / s
        if not p.exists():
            continue
        print(f"\n===== {s} =====", flush=True)
        rc |= subprocess.call([sys.executable, str(p)])
    sys.exit(rc)
