"""Synthetic trajectories with closed-form ground truth for the evaluation tests, plus
the fake estimator / simulator used to test compare and sweep without the real ones.

The fake run models a constant camera-IMU offset error the way the estimator suffers it:
the pose estimated at IMU time t is the true pose at t + (td_true - td_used), so its
position error is ~ v * |td_true - td_used| (times `visual_share`)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from vio.eval.metrics import Poses
from vio.eval.tum import write_tum

T0 = 1403636579.0   # EuRoC-like absolute stamps exercise float precision


def slalom(t, v0=2.0):
    """Closed-form slalom: back and forth along x (peak speed v0, so the speed sweeps from 0 to
    v0 and the mean velocity is ~0), weaving in y, bobbing in z; smooth yaw/pitch/roll.
    Returns Poses with the analytic velocity."""
    t = np.asarray(t, float)
    u = t - T0
    Lx = 6.0
    W, w2, w3 = v0 / Lx, 2 * np.pi / 3.0, 2 * np.pi / 5.0
    B, C = 0.8, 0.3
    p = np.column_stack([Lx * np.sin(W * u), B * np.sin(w2 * u), C * np.sin(w3 * u)])
    v = np.column_stack([Lx * W * np.cos(W * u), B * w2 * np.cos(w2 * u), C * w3 * np.cos(w3 * u)])
    R = Rotation.from_euler("zyx", np.column_stack([0.8 * np.sin(0.3 * u), 0.05 * np.cos(0.7 * u), 0.1 * np.sin(1.3 * u)]))
    return Poses(t, p, R.as_quat(scalar_first=True), v)


def transform(poses: Poses, yaw_deg=30.0, rp_deg=(0.0, 0.0), shift=(5.0, -3.0, 1.0), scale=1.0) -> Poses:
    R = Rotation.from_euler("zyx", [yaw_deg, rp_deg[0], rp_deg[1]], degrees=True)
    p = scale * R.apply(poses.p) + np.asarray(shift)
    return Poses(poses.t_s, p, (R * poses.R).as_quat(scalar_first=True))


def estimate(t, td_err_s=0.0, noise_m=0.0, seed=0, v0=2.0, visual_share=1.0, **tf) -> Poses:
    """The fake estimator's output at stamps t: truth at t + visual_share*td_err_s, noisy,
    in an arbitrary world frame."""
    rng = np.random.default_rng(seed)
    g = slalom(np.asarray(t) + visual_share * td_err_s, v0)
    p = g.p + rng.normal(0.0, noise_m, g.p.shape)
    return transform(Poses(np.asarray(t, float), p, g.q), **tf) if tf else Poses(np.asarray(t, float), p, g.q)


def camera_stamps(duration=30.0, rate=20.0, start=0.5):
    return T0 + start + np.arange(int(duration * rate)) / rate


def gt_stamps(duration=31.0, rate=200.0):
    return T0 + np.arange(int(duration * rate) + 1) / rate


class FakeGroundTruth:
    """Duck-typed vio.datasets.types.GroundTruth."""
    def __init__(self, poses: Poses):
        self.t_ns = np.round((poses.t_s - T0) * 1e9).astype(np.int64) + np.int64(T0 * 1e9)
        self.p, self.q, self.v, self.bg, self.ba = poses.p, poses.q, poses.v, None, None

    def __len__(self):
        return len(self.t_ns)


def write_fake_sequence(seq_dir, v0=2.0, td_true_ms=-12.0, duration=30.0, exposure=False):
    """A 'sequence' the fake loader understands: params.json + truth json beside it."""
    seq_dir = Path(seq_dir)
    seq_dir.mkdir(parents=True, exist_ok=True)
    (seq_dir / "fake_params.json").write_text(json.dumps({"v0": v0, "duration": duration, "exposure": exposure}))
    Path(str(seq_dir) + ".truth.json").write_text(json.dumps({"td_true_s": td_true_ms * 1e-3}))
    return seq_dir


def fake_load_sequence(seq_dir):
    """Stands in for vio.datasets.io.load_sequence on a fake sequence."""
    from types import SimpleNamespace
    seq_dir = Path(seq_dir)
    prm = json.loads((seq_dir / "fake_params.json").read_text())
    gt = slalom(gt_stamps(prm["duration"] + 1.0), prm["v0"])
    cam = camera_stamps(prm["duration"])
    t_ns = np.round((cam - T0) * 1e9).astype(np.int64) + np.int64(T0 * 1e9)
    ex = (5e6 + 3e6 * np.sin(np.arange(t_ns.size) / 40.0)).astype(np.int64) if prm["exposure"] else None
    return SimpleNamespace(gt=FakeGroundTruth(gt), frames=SimpleNamespace(t_ns=t_ns, exposure_ns=ex))


def fake_run_sequence(source, out_dir, config=None, td_mode="online", td_init_ms=0.0, models=None, **kw):
    """Stands in for vio.pipeline.run_sequence: writes trajectory.tum, td.csv, summary.json.
    fixed: td stays at td_init; online: td converges to the truth (to 0.2 ms)."""
    source, out_dir = Path(source), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    prm = json.loads((source / "fake_params.json").read_text())
    td_true = json.loads(Path(str(source) + ".truth.json").read_text())["td_true_s"]
    t = camera_stamps(prm["duration"])
    n = t.size
    if td_mode == "fixed":
        td = np.full(n, td_init_ms * 1e-3)
        sig = np.zeros(n)
        status = ["fixed"] * n
    else:
        k = np.arange(n)
        td = td_true + (td_init_ms * 1e-3 - td_true) * np.exp(-k / 30.0) + 2e-4
        sig = 3e-3 * np.exp(-k / 60.0) + 2e-4
        status = ["estimating"] * n
        for i in range(n // 3, min(n, n // 3 + 40)):
            status[i] = "held"
    # the estimator's pose at t carries the offset error that remains
    est = estimate(t, td_err_s=td_true - td[-1], noise_m=0.002, seed=1, v0=prm["v0"], yaw_deg=10.0, shift=(1.0, 2.0, 0.0))
    write_tum(out_dir / "trajectory.tum", est)
    with open(out_dir / "td.csv", "w") as fh:
        fh.write("#t [s],td [s],sigma [s],excitation,status\n")
        for i in range(n):
            fh.write(f"{t[i]:.9f},{td[i]:.9f},{sig[i]:.9f},{1.0:.3f},{status[i]}\n")
    summary = {"sequence": str(source), "td_mode": td_mode, "models": list(models or ["time_offset"]),
               "td_final_s": float(td[-1]), "td_sigma_s": float(sig[-1]), "frames": int(n),
               "duration_s": float(t[-1] - t[0]), "wall_time_s": 1.5, "realtime_factor": float((t[-1] - t[0]) / 1.5),
               "counters": {}}
    (out_dir / "summary.json").write_text(json.dumps(summary))
    return summary


class FakeSim:
    def __init__(self, v0, duration, td_ms):
        self.v0, self.duration, self.td_ms = v0, duration, td_ms

    def write(self, out_dir):
        write_fake_sequence(out_dir, self.v0, self.td_ms, self.duration)
        return Path(out_dir)


def fake_simulate(route="slalom", speed=2.0, duration=30.0, seed=0, effects=(), **kw):
    td_ms = 0.0
    for e in effects:
        name, _, args = e.partition(":")
        if name == "time_offset":
            td_ms = float(dict(a.split("=") for a in args.split(","))["td_ms"])
    return FakeSim(speed, duration, td_ms)


# ---- sanity of the helpers themselves
def test_slalom_velocity_is_the_derivative_of_position():
    t = T0 + np.linspace(1, 20, 50)
    h = 1e-2   # stamps near 1.4e9 s resolve only 2.4e-7 s
    num = (slalom(t + h).p - slalom(t - h).p) / (2 * h)
    assert np.allclose(num, slalom(t).v, atol=2e-3)
    s = np.linalg.norm(slalom(t).v, axis=1)
    assert s.min() < 0.8 and s.max() > 2.4     # the speed really varies within a run
