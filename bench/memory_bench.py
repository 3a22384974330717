"""Memory benchmark (issue: memory flat in run length).

Simulates slalom sequences of 1, 5 and 10 minutes (camera stamps 12 ms late: td = -12 ms),
runs `vio run SEQ --td online --td-init-ms 0` on each in a subprocess and samples that
process's resident memory (VmRSS, /proc) every 0.5 s. Prints per length: the resident memory
once the sequence is loaded, the median and the largest while the frames run, the peak
(VmHWM: the largest, which is while tracks.csv is parsed: the reader holds the text and its
lines at once), CPU seconds and data seconds per CPU-second.
Nothing asserted; OMP_NUM_THREADS=1.

    python bench/memory_bench.py [--minutes 1,5,10] [--route slalom:3.4] [--out DIR]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
VIO = [sys.executable, "-c", "import sys; from vio.cli import main; sys.exit(main())"]


def _status(pid: int) -> dict:
    out = {}
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            k, _, v = line.partition(":")
            if k in ("VmRSS", "VmHWM"):
                out[k] = int(v.split()[0]) / 1024.0      # kB -> MB
    except (FileNotFoundError, ProcessLookupError):
        pass
    return out


def run_one(seq: Path, run: Path, cfg: Path) -> dict:
    cmd = VIO + ["run", str(seq), "--out", str(run), "--td", "online", "--td-init-ms", "0",
                 "--config", str(cfg), "--no-progress", "--no-mcap"]
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    samples = []                 # (wall s, rss MB)
    hwm = 0.0
    t0 = time.perf_counter()
    while p.poll() is None:
        s = _status(p.pid)
        if "VmRSS" in s:
            samples.append((time.perf_counter() - t0, s["VmRSS"]))
            hwm = max(hwm, s.get("VmHWM", 0.0))
        time.sleep(0.5)
    err = p.stderr.read()
    if p.returncode != 0:
        raise SystemExit(f"vio run {seq} failed ({p.returncode}):\n{err[-2000:]}")
    summ = json.loads((run / "summary.json").read_text())
    return {"samples": samples, "hwm": hwm, "summary": summ}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", default="1,5,10")
    ap.add_argument("--route", default="slalom:3.4")
    ap.add_argument("--out", default="/tmp/memory_bench")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    route, speed = a.route.split(":")
    cfg = out / "config.yaml"
    cfg.write_text("output:\n  progress: false\n  mcap: false\n")
    rows = []
    for m in [float(x) for x in a.minutes.split(",")]:
        seq = out / f"{route}_{m:g}min"
        if not seq.with_name(seq.name + ".truth.json").exists():   # written last by simulate
            subprocess.run(VIO + ["simulate", "--route", route, "--speed", speed,
                                  "--duration", str(60 * m), "--effect", "time_offset:td_ms=-12",
                                  "--out", str(seq), "--force"], check=True,
                           stdout=subprocess.DEVNULL)
        r = run_one(seq, out / f"run_{m:g}min", cfg)
        s = r["samples"]
        # "loaded": the first sample after the RSS stops its initial climb (the sequence and
        # its observations are in memory); the frame loop runs from there
        rss = [x[1] for x in s]
        n = len(rss)
        body = rss[n // 10: max(n // 10 + 1, n - max(2, n // 20))] or rss
        body_sorted = sorted(body)
        rows.append({"minutes": m, "loaded_mb": body[0], "median_mb": body_sorted[len(body) // 2],
                     "max_running_mb": max(body), "peak_mb": r["hwm"],
                     "cpu_s": r["summary"]["cpu_time_s"],
                     "rt_per_cpu": r["summary"]["realtime_per_cpu_s"],
                     "td_ms": 1e3 * r["summary"]["td_final_s"]})
        print(json.dumps(rows[-1]), flush=True)
    print(f"\nslalom {speed} m/s, camera 12 ms late (td = -12 ms), td online from 0; "
          f"{os.cpu_count()} cores, OMP_NUM_THREADS={os.environ['OMP_NUM_THREADS']}")
    print(f"{'data':>6} {'loaded MB':>10} {'median MB':>10} {'max run MB':>11} {'peak MB':>8} "
          f"{'CPU s':>7} {'rt/CPU':>7} {'td ms':>8}")
    for r in rows:
        print(f"{r['minutes']:>4g} m {r['loaded_mb']:>10.0f} {r['median_mb']:>10.0f} "
              f"{r['max_running_mb']:>11.0f} {r['peak_mb']:>8.0f} {r['cpu_s']:>7.0f} "
              f"{r['rt_per_cpu']:>7.2f} {r['td_ms']:>8.2f}")
    (out / "memory.json").write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
