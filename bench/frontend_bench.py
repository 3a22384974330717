"""Benchmark of the image front end (vio.frontend): time per 752x480 frame, by stage, and
accuracy against exact truth. Prints figures and writes bench_out/frontend_bench.json; not run
by pytest.

  .venv/bin/python bench/frontend_bench.py                 # plane scene + simulator
  .venv/bin/python bench/frontend_bench.py --duration 60   # the issue's 60 s sequences

Sources: (1) the textured plane of vio.datasets.sim.plane (exact truth for any tracked point) with
an auto-exposure-like brightness swing; (2) the project's simulator (vio.datasets.sim) with
images, slalom 3.4 m/s and figure8, auto-exposure 1-20 ms, when it is installed.
Timing is the front end only (image rendering/loading excluded), single process.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np


def machine() -> str:
    cpu = platform.processor() or "?"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import cv2
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return (f"{cpu}, {os.cpu_count()} cores, OpenCV {cv2.__version__} ({cv2.getNumThreads()} threads), "
            f"load average {load:.1f} at start")


def bench_plane(n_frames: int, config: dict, speed: float = 1.5) -> dict:
    from vio.factors.camera import CameraModel
    from vio.frontend import KltFrontend
    from vio.datasets.sim.plane import PlaneScene, default_calib

    cam = CameraModel(default_calib())
    scene = PlaneScene(cam, seed=11)
    rng = np.random.default_rng(0)
    fe = KltFrontend(cam, config)
    start, errs, verr, vtrue, per_frame, n_feat, cpu = {}, [], [], [], [], [], []
    prev = None
    for k in range(n_frames):
        t = k / 20.0
        R, C = scene.pose(t, speed=speed)
        gain = 0.35 + 0.75 * (0.5 + 0.5 * np.sin(2 * np.pi * t / 6.0))   # x3 brightness swing, 6 s
        img = scene.render(R, C, gain=gain, rng=rng)
        t0, c0 = time.perf_counter(), time.process_time()
        ft = fe.process(int(round(t * 1e9)), img)
        per_frame.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        n_feat.append(len(ft))
        for i, tid in enumerate(ft.track_id.tolist()):
            if tid not in start:
                start[tid] = scene.plane_point(R, C, ft.uv[i:i + 1])[0]
        XY = np.array([start[i] for i in ft.track_id.tolist()])
        uv_t, xy_t = scene.project(R, C, XY)
        old = ft.age > 1
        errs.append(np.linalg.norm(uv_t - ft.uv, axis=1)[old])
        if prev is not None:
            _, xy_p = scene.project(*prev, XY[old])
            v = (xy_t[old] - xy_p) * 20.0
            vtrue.append(np.linalg.norm(v, axis=1))
            verr.append(np.linalg.norm(ft.vel_xy[old] - v, axis=1))
        prev = (R, C)
    e, vt, ve = np.concatenate(errs), np.concatenate(vtrue), np.concatenate(verr)
    big = vt > 0.05
    ms = 1e3 * np.array(per_frame[1:])
    return {"frames": n_frames, "ms_per_frame_mean": float(ms.mean()),
            "cpu_ms_per_frame_mean": 1e3 * float(np.mean(cpu[1:])),
            "ms_per_frame_median": float(np.median(ms)), "ms_per_frame_p95": float(np.percentile(ms, 95)),
            "ms_by_stage": {k: round(v, 3) for k, v in fe.ms_per_frame().items()},
            "px_err_median": float(np.median(e)), "px_err_p90": float(np.percentile(e, 90)),
            "vel_rel_err_median": float(np.median(ve[big] / vt[big])),
            "features_per_frame": float(np.mean(n_feat)), "counters": dict(fe.counters)}


def bench_sim(route: str, speed: float, duration: float, config: dict) -> dict:
    from vio.datasets.sim.core import simulate
    from vio.frontend import KltFrontend
    from vio.eval.frontend_eval import score_against_simulation
    from vio.factors.camera import CameraModel

    t0 = time.perf_counter()
    sim = simulate(route=route, speed=speed, duration=duration, seed=0, images=True,
                   exposure="auto", effects=["time_offset:td_ms=-12"], progress=True)
    t_sim = time.perf_counter() - t0
    fe = KltFrontend(CameraModel(sim.seq.cam), config)
    frames, per_frame, cpu = [], [], []
    from tqdm import tqdm
    for k in tqdm(range(len(sim.seq.frames)), desc=f"front end {route}", unit="frame"):
        img = sim.images[k]
        t1, c1 = time.perf_counter(), time.process_time()
        frames.append(fe.process(int(sim.seq.frames.t_ns[k]), img))
        per_frame.append(time.perf_counter() - t1)
        cpu.append(time.process_time() - c1)
    score = score_against_simulation(frames, sim)
    ms = 1e3 * np.array(per_frame[1:])
    return {"route": route, "speed": speed, "duration_s": duration, "frames": len(frames),
            "simulate_s": round(t_sim, 1), "ms_per_frame_mean": float(ms.mean()),
            "cpu_ms_per_frame_mean": 1e3 * float(np.mean(cpu[1:])),
            "ms_per_frame_median": float(np.median(ms)), "ms_per_frame_p95": float(np.percentile(ms, 95)),
            "ms_by_stage": {k: round(v, 3) for k, v in fe.ms_per_frame().items()},
            **score, "counters": dict(fe.counters)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300, help="plane-scene frames (20 Hz)")
    ap.add_argument("--duration", type=float, default=20.0, help="simulated sequence length [s]")
    ap.add_argument("--no-sim", action="store_true", help="skip the simulator sequences")
    ap.add_argument("--config", type=str, default="{}", help="front-end options as JSON")
    ap.add_argument("--out", type=Path, default=Path("bench_out/frontend_bench.json"))
    args = ap.parse_args()
    config = json.loads(args.config)
    result = {"machine": machine(), "config": config, "plane": bench_plane(args.frames, config)}
    print(f"machine: {result['machine']}")
    p = result["plane"]
    print(f"plane 752x480, {p['frames']} frames, x3 brightness swing: {p['ms_per_frame_mean']:.2f} ms/frame "
          f"(median {p['ms_per_frame_median']:.2f}, p95 {p['ms_per_frame_p95']:.2f}, CPU {p['cpu_ms_per_frame_mean']:.2f}); "
          f"by stage {p['ms_by_stage']}")
    print(f"   pixel error median {p['px_err_median']:.3f} px (p90 {p['px_err_p90']:.3f}), "
          f"velocity error median {100 * p['vel_rel_err_median']:.1f} %")
    if not args.no_sim:
        try:
            import vio.datasets.sim.images  # noqa: F401
        except ImportError as exc:
            print(f"simulator with images not available ({exc}); skipped")
        else:
            result["sim"] = []
            for route, speed in (("slalom", 3.4), ("figure8", 2.0)):
                s = bench_sim(route, speed, args.duration, config)
                result["sim"].append(s)
                print(f"sim {route} {speed} m/s {s['frames']} frames: {s['ms_per_frame_mean']:.2f} ms/frame "
                      f"(median {s['ms_per_frame_median']:.2f}, p95 {s['ms_per_frame_p95']:.2f}, CPU {s['cpu_ms_per_frame_mean']:.2f}); "
                      f"by stage {s['ms_by_stage']}")
                print(f"   pixel error median {s['px_err_median']:.3f} px, velocity error median "
                      f"{100 * s['vel_rel_err_median']:.1f} %, observations associated {100 * s['obs_associated']:.1f} %, "
                      f"id switches {100 * s['id_switch_rate']:.2f} %, off track {100 * s['off_track_rate']:.1f} %, track length median "
                      f"{s['track_len_median']:.0f} frames, features/frame {s['features_per_frame']:.0f}, "
                      f"apparent time bias {s['time_bias_ms']:+.3f} ms")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
