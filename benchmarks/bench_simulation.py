"""PDM simulation speed: batched torch ``simulate`` vs the official algorithm in NumPy, side by side.

The baseline is a literal NumPy transcription of NAVSIM's ``PDMSimulator.simulate_proposals``
(``BatchLQRTracker`` + ``BatchKinematicBicycleModel``: the 80 x 40 design matrix with ``pinv``, the
10-step ``einsum`` composition per step), called the way the official evaluation calls it: one
``[reference, proposal]`` pair per proposal. Both sides get the same resampled references; the script
checks that they agree before timing.

Measured per batch size N (proposals, all different):

* ``resample``: ``resample_to_states`` (ego frame -> 41 global states);
* ``fits``: the velocity and curvature least-squares profiles (``fit_velocity_profile``,
  ``fit_curvature_profile``);
* ``simulate``: the whole ``simulate`` call (fits + the 40-step LQR / bicycle loop); ``loop`` = simulate
  minus fits;
* ``simulate CPU``: the same call timed with the process CPU clock (robust to other jobs sharing the
  cores, exact for one thread);
* ``numpy_pairwise``: the baseline, one official-style call per proposal (timed on up to 64 proposals and
  scaled per proposal);
* comfort on the simulated states (second table): ``comfort_v1``, ``history_comfort`` (a 14-state
  history shared by all proposals) and ``extended_comfort`` (against a second simulation).

Usage:
    python benchmarks/bench_simulation.py [--sizes 1 64 512 4096] [--repeats 5] [--threads 2]
        [--markdown benchmarks/results/simulation.md]
"""

from __future__ import annotations

import argparse
import datetime
import math
import os
import platform
import time

import numpy as np
import torch

from explorevla_rl.scoring.comfort import comfort_v1, extended_comfort, history_comfort, history_states
from explorevla_rl.scoring.simulation import (
    fit_curvature_profile,
    fit_velocity_profile,
    initial_state,
    simulate,
)
from explorevla_rl.scoring.trajectory import resample_to_states

WHEEL_BASE_M = 3.089


# ------------------------------------------------------------------------------------- NumPy baseline


def _np_wrap(a):
    return np.arctan2(np.sin(a), np.cos(a))


def _np_profiles(poses, dt=0.1):
    """Velocity and curvature profiles exactly as batch_lqr_utils computes them (pinv, normal matrix)."""
    b = poses.shape[0]
    d = np.diff(poses, axis=1)
    xy, dh = d[..., :2], _np_wrap(d[..., 2])
    m = xy.shape[1]
    y = xy.reshape(b, -1)
    col = np.zeros(y.shape)
    col[:, 0::2], col[:, 1::2] = np.cos(poses[:, :-1, 2]), np.sin(poses[:, :-1, 2])
    a = np.repeat(col[..., None] * dt**2, m, axis=2)
    a[..., 0] = col * dt
    a[:, np.repeat(np.triu(np.ones((m, m), dtype=bool), k=1), 2, axis=0)] = 0.0
    banded = np.zeros((m - 2, m - 1))
    eye = np.eye(m - 2)
    banded[:, 1:] = eye
    banded[:, :-1] = -eye
    r = np.repeat(np.block([np.zeros((m - 2, 1)), banded])[None], b, axis=0)
    at, rt = a.transpose(0, 2, 1), r.transpose(0, 2, 1)
    inter = np.einsum("bij,bjk->bik", np.linalg.pinv(at @ a + 1e-4 * rt @ r), at)
    z = np.einsum("bij,bj->bi", inter, y)
    v = z[:, :1] + np.pad(np.cumsum(z[:, 1:] * dt, axis=-1), [(0, 0), (1, 0)])
    c = np.repeat(np.tri(m)[None], b, axis=0)
    c[:, :, 0] = v * dt
    c[:, 1:, 1:] *= (v * dt**2)[:, None, 1:].transpose(0, 2, 1)
    q = 1e-2 * np.eye(m)
    q[0, 0] = 1e-10
    ct = c.transpose(0, 2, 1)
    w = np.einsum("bij,bj->bi", np.einsum("bij,bjk->bik", np.linalg.pinv(ct @ c + q), ct), dh)
    k = w[:, :1] + np.pad(np.cumsum(w[:, 1:] * dt, axis=-1), [(0, 0), (1, 0)])
    return v, k


def numpy_simulate(reference, initial, dt=0.1):
    """The official simulation of a batch ``reference [B, 41, 3]`` from ``initial [B, 11]``."""
    b = reference.shape[0]
    v_prof, k_prof = _np_profiles(reference, dt)
    states = np.zeros((b, 41, 11))
    states[:, 0] = initial
    dtm = int(dt * 1e6) * 1e-6
    for i in range(40):
        s = states[:, i]
        ref = reference[:, i]
        e_lat = -(s[:, 0] - ref[:, 0]) * np.sin(ref[:, 2]) + (s[:, 1] - ref[:, 1]) * np.cos(ref[:, 2])
        e_h = _np_wrap(s[:, 2] - ref[:, 2])
        v = s[:, 3]
        r_idx = min(i + 10, 39)
        v_ref = v_prof[:, r_idx]
        kap = np.zeros((b, 10))
        kap[:, : r_idx - i] = k_prof[:, i:r_idx]
        kap[:, r_idx - i :] = k_prof[:, r_idx, None]
        stop = (v_ref <= 0.2) & (v <= 0.2)
        acc = np.where(stop, -0.5 * (v - v_ref), -1 / (1.0 * 10 * 1.0 + 1) * 1.0 * 10 * (v - v_ref))
        u = v[:, None] + np.pad(np.cumsum(np.repeat(acc[:, None], 10, 1) * dt, -1), [(0, 0), (1, 0)])[:, :10]
        mats = np.tile(np.eye(3)[None, None], [10, b, 1, 1])
        mats[:, :, 0, 1] = u.T * dt
        mats[:, :, 1, 2] = u.T * dt / WHEEL_BASE_M
        aff = np.zeros((10, b, 3))
        aff[:, :, 1] = -u.T * kap.T * dt
        phi, gam, g = np.tile(np.eye(3)[None], [b, 1, 1]), np.zeros((b, 3, 1)), np.zeros((b, 3))
        b_in = np.array([[0.0], [0.0], [dt]])
        for mat, af in zip(mats, aff):
            phi = np.einsum("bij,bjk->bik", mat, phi)
            gam = np.einsum("bij,bjk->bik", mat, gam) + b_in
            g = np.einsum("bij,bj->bi", mat, g) + af
        e = np.einsum("bij,bj->bi", phi, np.stack([e_lat, e_h, s[:, 7]], -1)) + g
        e[:, 1:] = _np_wrap(e[:, 1:])
        btq = np.einsum("bij,jk->bik", gam.transpose(0, 2, 1), np.diag([1.0, 10.0, 0.0]))
        steer = (-1 / (np.einsum("bij,bji->bi", btq, gam) + 1.0) * np.einsum("bij,bj->bi", btq, e))[:, 0]
        steer = np.where(stop, 0.0, steer)
        a_new = dtm / (dtm + 0.2) * (acc - s[:, 5]) + s[:, 5]
        ideal = dtm * steer + s[:, 7]
        rate = (dtm / (dtm + 0.05) * (ideal - s[:, 7]) + s[:, 7] - s[:, 7]) / dtm
        n = states[:, i + 1]
        n[:, 0] = s[:, 0] + v * np.cos(s[:, 2]) * dtm
        n[:, 1] = s[:, 1] + v * np.sin(s[:, 2]) * dtm
        n[:, 2] = (s[:, 2] + v * np.tan(s[:, 7]) / WHEEL_BASE_M * dtm + np.pi) % (2 * np.pi) - np.pi
        n[:, 3] = v + a_new * dtm
        n[:, 5] = a_new
        n[:, 7] = np.clip(s[:, 7] + rate * dtm, -np.pi / 3, np.pi / 3)
        n[:, 8] = rate
        n[:, 9] = n[:, 3] * np.tan(n[:, 7]) / WHEEL_BASE_M
        n[:, 10] = (n[:, 9] - s[:, 9]) / dtm
    return states


# ------------------------------------------------------------------------------------- inputs and timing


def make_inputs(n: int, seed: int = 0):
    """``n`` varied 8 x 0.5 s proposals at UTM-scale coordinates: speeds 0-20 m/s, curves, braking."""
    g = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    t = torch.arange(1, 9, dtype=f64) * 0.5
    speed = torch.rand(n, 1, generator=g, dtype=f64) * 20.0
    accel = (torch.rand(n, 1, generator=g, dtype=f64) - 0.6) * 4.0
    curvature = (torch.rand(n, 1, generator=g, dtype=f64) - 0.5) * 0.1
    s = torch.clamp(speed * t + 0.5 * accel * t**2, min=0.0)
    s = torch.cummax(s, dim=-1).values
    heading = curvature * s
    x = torch.where(curvature.abs() > 1e-6, torch.sin(heading) / curvature, s)
    y = torch.where(curvature.abs() > 1e-6, (1 - torch.cos(heading)) / curvature, torch.zeros_like(s))
    poses = torch.stack([x, y, heading], dim=-1)  # [n, 8, 3]
    origin = torch.cat(
        [
            4.5e5 + 1e3 * torch.rand(n, 1, generator=g, dtype=f64),
            5.2e6 + 1e3 * torch.rand(n, 1, generator=g, dtype=f64),
            (torch.rand(n, 1, generator=g, dtype=f64) - 0.5) * 2 * math.pi,
        ],
        dim=-1,
    )
    velocity = torch.cat([speed, torch.zeros_like(speed)], dim=-1)
    acceleration = torch.cat([accel, torch.zeros_like(accel)], dim=-1)
    s0 = initial_state(origin, velocity, acceleration, torch.zeros(n, dtype=f64))
    return poses, origin, s0


def best_time_s(fn, repeats: int, clock=time.perf_counter) -> float:
    fn()
    best = math.inf
    for _ in range(repeats):
        start = clock()
        fn()
        best = min(best, clock() - start)
    return best


def _row_line(row: dict) -> str:
    return (
        f"| {row['n']} | {row['resample_ms']:.2f} | {row['fits_ms']:.2f} | {row['loop_ms']:.2f} | "
        f"{row['simulate_ms']:.2f} | {row['simulate_cpu_ms']:.2f} | {row['sim_per_s']:.0f} | "
        f"{row['total_per_s']:.0f} | "
        f"{row['numpy_per_s']:.0f} | {row['speedup']:.0f}x |"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 512, 4096])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--baseline-max", type=int, default=64, help="proposals timed for the NumPy baseline")
    parser.add_argument("--markdown", type=str, default=None, help="write the table to this file")
    parser.add_argument(
        "--note", type=str, default="", help="free text appended to the markdown (conditions)"
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    # agreement check first (the baseline is the official algorithm, literally)
    poses, origin, s0 = make_inputs(64, seed=1)
    ref = resample_to_states(poses, origin, interval_s=0.5)
    ours = simulate(ref, s0).numpy()
    theirs = numpy_simulate(ref.numpy(), s0.numpy())
    diff = np.abs(ours - theirs)
    diff[..., 2] = np.abs((ours[..., 2] - theirs[..., 2] + np.pi) % (2 * np.pi) - np.pi)
    max_diff = float(diff.max())
    print(f"max |torch - numpy official algorithm| over 64 proposals: {max_diff:.2e}")

    rows = []
    header = (
        "| N | resample ms | fits ms | loop ms | simulate ms | simulate CPU ms | simulate proposals/s | "
        "resample+simulate proposals/s | numpy pairwise proposals/s | speed-up |"
    )
    print(header)
    print("|" + "---|" * 10)
    for n in args.sizes:
        poses, origin, s0 = make_inputs(n)
        ref = resample_to_states(poses, origin, interval_s=0.5)
        t_res = best_time_s(lambda: resample_to_states(poses, origin, interval_s=0.5), args.repeats)  # noqa: B023
        t_fit = best_time_s(
            lambda: fit_curvature_profile(ref, fit_velocity_profile(ref)),  # noqa: B023
            args.repeats,
        )
        t_sim = best_time_s(lambda: simulate(ref, s0), args.repeats)  # noqa: B023
        t_sim_cpu = best_time_s(lambda: simulate(ref, s0), args.repeats, clock=time.process_time)  # noqa: B023
        m = min(n, args.baseline_max)
        ref_np, s0_np = ref[:m].numpy(), s0[:m].numpy()
        pair_ref = ref_np[0]

        def pairwise(ref_np=ref_np, s0_np=s0_np, pair_ref=pair_ref, m=m):
            for j in range(m):
                numpy_simulate(np.stack([pair_ref, ref_np[j]]), np.stack([s0_np[j], s0_np[j]]))

        t_np = best_time_s(pairwise, max(1, args.repeats // 2)) / m * n
        row = {
            "n": n,
            "resample_ms": 1e3 * t_res,
            "fits_ms": 1e3 * t_fit,
            "loop_ms": 1e3 * max(t_sim - t_fit, 0.0),
            "simulate_ms": 1e3 * t_sim,
            "simulate_cpu_ms": 1e3 * t_sim_cpu,
            "sim_per_s": n / t_sim,
            "total_per_s": n / (t_sim + t_res),
            "numpy_per_s": n / t_np,
            "speedup": t_np / (t_sim + t_res),
        }
        rows.append(row)
        print(_row_line(row))
    comfort_header = "| N | comfort_v1 ms | history_comfort ms | extended_comfort ms |"
    comfort_rows = []
    print(comfort_header)
    print("|" + "---|" * 4)
    t_us = torch.tensor([8_500_000, 9_000_000, 9_500_000, 10_000_000])
    for n in args.sizes:
        poses, origin, s0 = make_inputs(n)
        states = simulate(resample_to_states(poses, origin, interval_s=0.5), s0)
        prev = simulate(resample_to_states(poses.flip(0), origin, interval_s=0.5), s0)
        past = states[0, [0, 5, 10, 15], :]
        hist, valid = history_states(t_us, past[:, :3], past[:, 3:5], past[:, 5:7])
        t_c1 = best_time_s(lambda: comfort_v1(states), args.repeats)  # noqa: B023
        t_hc = best_time_s(lambda: history_comfort(hist, valid, states), args.repeats)  # noqa: B023
        t_ec = best_time_s(lambda: extended_comfort(states, prev), args.repeats)  # noqa: B023
        line = f"| {n} | {1e3 * t_c1:.2f} | {1e3 * t_hc:.2f} | {1e3 * t_ec:.2f} |"
        comfort_rows.append(line)
        print(line)
    last = rows[-1]
    shares = {
        "resample": last["resample_ms"],
        "fits": last["fits_ms"],
        "loop": last["loop_ms"],
    }
    total = sum(shares.values())
    share_line = ", ".join(f"{k} {100 * v / total:.0f}%" for k, v in shares.items())
    print(f"share of time at N={last['n']}: {share_line}")

    if args.markdown:
        with open(args.markdown, "w") as fh:
            fh.write("# PDM simulation (LQR tracker + kinematic bicycle)\n\n")
            fh.write(f"- date: {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC\n")
            fh.write(f"- machine: 2-core x86_64 CPU, no GPU ({platform.processor() or platform.machine()})\n")
            fh.write(f"- torch {torch.__version__}, {args.threads} threads, best of {args.repeats} runs\n")
            sizes = " ".join(map(str, args.sizes))
            fh.write(
                "- command: `PYTHONPATH=. python benchmarks/bench_simulation.py "
                f"--sizes {sizes} --repeats {args.repeats} --threads {args.threads}`\n"
            )
            fh.write(
                "- baseline: the official algorithm transcribed literally in NumPy (pinv of the 80 x 40 "
                "design, 10-step einsum composition), one [reference, proposal] call per proposal as the "
                f"official evaluation does; max |difference| to ours {max_diff:.1e}\n\n"
            )
            fh.write(header + "\n|" + "---|" * 10 + "\n")
            for row in rows:
                fh.write(_row_line(row) + "\n")
            fh.write(f"\nShare of time at N={last['n']}: {share_line}.\n\n")
            fh.write(comfort_header + "\n|" + "---|" * 4 + "\n" + "\n".join(comfort_rows) + "\n")
            load = " / ".join(f"{x:.1f}" for x in os.getloadavg())
            fh.write(f"\nLoad average during the run (1 / 5 / 15 min): {load}.\n")
            if args.note:
                fh.write(f"\n{args.note}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
