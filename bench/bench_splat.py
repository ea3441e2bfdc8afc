"""Benchmark of the contact splat renderer against the NumPy loop reference.

Frames/s for N contacts per frame at 256x256 (batch 1 and 1024 by default), the NumPy reference's
frames/s on the same scenes, and the memory floor of the batched call: the output's bytes over
the device-to-device copy bandwidth measured in the same run (bytes read + written per second).

``--methods`` times the renderer's methods side by side in the same run: ``auto`` (the public
call, the backend's default), ``loops`` (the CPU method), ``scatter`` (the GPU method; on the
CPU in chunks of 1 frame, its previous CPU default), ``tiles`` and ``pallas`` (the Pallas/Triton
kernel; ``pallas-16x64-w8`` names another block and warp count, ``pallas-unbanded`` the kernel
whose programs walk all N contacts instead of their band of rows). Every method's images of the
reference's frames are checked against the NumPy reference (``max err`` column). ``--rounds R`` alternates the methods R times
per configuration and keeps each one's median, so that a varying load on the machine hits all
of them alike.

    python -m bench.bench_splat [--out runs/bench_splat.json] [--ns 8,64,256] [--batches 1,1024]
                                [--methods auto,scatter] [--rounds 3]

Prints a table and writes JSON (device, jax version, commit, every row).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

import chronodreamer_jax  # noqa: F401  (sets the CPU XLA flag before jax starts)
import jax
import jax.numpy as jnp
import numpy as np

from chronodreamer_jax import splat
from chronodreamer_jax.splat import Camera, SplatConfig, render_contact_splat

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from tests.splat_reference import render_contact_splat_reference  # noqa: E402


def git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=5)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, timeout=5).stdout.strip()
        return (out.stdout.strip() or "unknown") + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return os.environ.get("BENCH_COMMIT", "unknown")


def random_scenes(rng, batch, n, cfg):
    """Contacts spread over the view of a camera at the origin looking along +x (world = camera)."""
    depth = rng.uniform(0.3, 1.5, size=(batch, n))
    lateral = rng.uniform(-0.55, 0.55, size=(batch, n, 2)) * depth[..., None]
    points = np.concatenate([depth[..., None], lateral], axis=-1).astype(np.float32)
    forces = (rng.normal(size=(batch, n, 3)) * rng.uniform(0, 1.5 * cfg.m_max, (batch, n, 1))).astype(np.float32)
    valid = rng.uniform(size=(batch, n)) < 0.9
    f = (cfg.height / 2) / np.tan(np.deg2rad(30.0))
    cam = Camera(np.zeros((batch, 3), np.float32), np.tile(np.eye(3, dtype=np.float32), (batch, 1, 1)),
                 np.full(batch, f, np.float32), np.full(batch, f, np.float32),
                 np.full(batch, (cfg.width - 1) / 2, np.float32), np.full(batch, (cfg.height - 1) / 2, np.float32))
    return points, forces, valid, cam


def pallas_variant(name: str):
    """``(rows, cols, warps, stages)`` of a Pallas variant named ``pallas-RxC[-wW][-sS]``; warps
    and stages are None where the name leaves them out (shared with ``bench.bench_attention``)."""
    parts = name.split("-")
    try:
        rows, cols = (int(x) for x in parts[1].split("x"))
        extra = {p[0]: int(p[1:]) for p in parts[2:]}
    except (IndexError, ValueError):
        raise ValueError(f"bad pallas variant {name!r}; expected pallas-RxC[-wW][-sS]") from None
    if set(extra) - {"w", "s"}:
        raise ValueError(f"bad pallas variant {name!r}; expected pallas-RxC[-wW][-sS]")
    return rows, cols, extra.get("w"), extra.get("s")


def renderer(method: str, cfg: SplatConfig):
    """The jitted ``(points, forces, valid, camera) -> images`` call of one method."""
    if method == "auto":
        return jax.jit(lambda p, f, v, c: render_contact_splat(p, f, v, c, cfg))
    if method == "pallas-unbanded":  # every program walks all N contacts (the fourteenth session's kernel)
        return jax.jit(lambda p, f, v, c: splat._render_pallas(p, f, v, c, cfg, row_bands=False))
    if method.startswith("pallas-"):  # a block (and warps) other than the default's
        rows, cols, warps, stages = pallas_variant(method)
        if stages is not None:
            raise ValueError(f"the splat kernel takes no pipeline stages: {method!r}")
        tuned = {"warps": warps} if warps is not None else {}  # else the kernel's own default
        return jax.jit(lambda p, f, v, c: splat._render_pallas(p, f, v, c, cfg, block=(rows, cols), **tuned))
    if method not in splat._METHODS:
        raise ValueError(f"unknown method {method!r}; choose from auto, {', '.join(splat._METHODS)}")
    chunk = 1 if method == "scatter" and jax.default_backend() == "cpu" else None
    return jax.jit(lambda p, f, v, c: splat._render_batch(p, f, v, c, cfg, chunk, method))


def time_call(fn, *args, min_repeats=3, min_seconds=1.0):
    """Median seconds per call after a warm-up (compile) call; blocks on the result."""
    jax.block_until_ready(fn(*args))
    times = []
    start = time.perf_counter()
    while len(times) < min_repeats or time.perf_counter() - start < min_seconds:
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
        if len(times) >= 200:
            break
    return float(np.median(times))


def write_result(path: str, result: dict) -> None:
    """Writes a benchmark's JSON (creating its folder) and says where."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as fh:
        json.dump(result, fh, indent=2)
    print(f"wrote {path}")


def copy_bandwidth(nbytes: int) -> float:
    """Device copy bandwidth in bytes/s, counting bytes read plus bytes written."""
    x = jnp.arange(nbytes // 4, dtype=jnp.float32)
    scale = jax.jit(lambda a: a * 1.0001)  # one read and one write per element; not elided
    seconds = time_call(scale, x, min_repeats=10, min_seconds=0.5)
    return 2 * x.size * 4 / seconds


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="runs/bench_splat.json")
    parser.add_argument("--ns", default="8,64,256", help="contacts per frame")
    parser.add_argument("--batches", default="1,1024", help="frames per call")
    parser.add_argument("--size", type=int, default=256, help="image height = width")
    parser.add_argument("--ref-frames", type=int, default=2, help="frames the NumPy reference renders per N")
    parser.add_argument("--copy-mib", type=int, default=1024, help="buffer size of the bandwidth probe")
    parser.add_argument("--methods", default="auto", help="renderer methods: auto, loops, scatter, tiles, pallas[-RxC[-wW]], pallas-unbanded")
    parser.add_argument("--rounds", type=int, default=1, help="alternating timing rounds per configuration")
    args = parser.parse_args(argv)

    cfg = SplatConfig(height=args.size, width=args.size)
    ns = [int(x) for x in args.ns.split(",")]
    batches = [int(x) for x in args.batches.split(",")]
    device = jax.devices()[0]
    rng = np.random.default_rng(0)
    bandwidth = copy_bandwidth(args.copy_mib * 2**20)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    renders = {m: renderer(m, cfg) for m in methods}

    rows, failed = [], {}
    for n in ns:
        ref_p, ref_f, ref_v, ref_c = random_scenes(rng, args.ref_frames, n, cfg)
        t0 = time.perf_counter()
        expected = [render_contact_splat_reference(ref_p[i], ref_f[i], ref_v[i], ref_c.position[i], ref_c.R_cw[i],
                                                   ref_c.fx[i], ref_c.fy[i], ref_c.cx[i], ref_c.cy[i], cfg)
                    for i in range(args.ref_frames)]
        ref_fps = args.ref_frames / (time.perf_counter() - t0)
        # Each method against the reference on the reference's frames: a fast wrong kernel is no result.
        errors = {}
        for m in list(methods):
            try:
                got = np.asarray(renders[m](jnp.asarray(ref_p), jnp.asarray(ref_f), jnp.asarray(ref_v),
                                            jax.tree_util.tree_map(jnp.asarray, ref_c)))
            except Exception as exc:  # a kernel that does not compile here: report it, time the others
                print(f"  method {m} failed and is dropped: {type(exc).__name__}: {str(exc)[-400:]}", flush=True)
                failed[m] = f"{type(exc).__name__}: {str(exc)[-2000:]}"
                methods.remove(m)
                continue
            errors[m] = max(float(np.max(np.abs(got[i] - expected[i]))) for i in range(args.ref_frames))
        for batch in batches:
            p, f, v, c = random_scenes(rng, batch, n, cfg)
            p, f, v = jax.device_put(p), jax.device_put(f), jax.device_put(v)
            c = jax.device_put(c)
            times = {m: [] for m in methods}
            for _ in range(max(1, args.rounds)):
                for m in methods:
                    times[m].append(time_call(renders[m], p, f, v, c))
            out_bytes = batch * cfg.height * cfg.width * 3 * 4
            floor = out_bytes / bandwidth
            for m in methods:
                seconds = float(np.median(times[m]))
                rows.append(dict(n=n, batch=batch, method=m, seconds=seconds, round_seconds=times[m],
                                 fps=batch / seconds, numpy_fps=ref_fps, speedup=batch / seconds / ref_fps,
                                 floor_seconds=floor, x_floor=seconds / floor, max_error=errors[m]))
                print(f"  N={n:4d} batch={batch:5d} {m:>16}: {seconds * 1e3:9.3f} ms/call "
                      f"({seconds / batch * 1e3:.3f} ms/frame)", flush=True)

    result = dict(
        benchmark="splat", device=str(device.device_kind), platform=device.platform, jax=jax.__version__,
        python=platform.python_version(), commit=git_commit(), image=[cfg.height, cfg.width],
        copy_bandwidth_GBps=bandwidth / 1e9, rows=rows, failed_methods=failed,
    )
    print(f"\ncontact splat {cfg.height}x{cfg.width} on {device.device_kind} ({device.platform}), jax "
          f"{jax.__version__}, commit {result['commit']}; copy bandwidth {bandwidth / 1e9:.1f} GB/s (read+write)")
    header = (f"{'N':>5} {'batch':>6} {'method':>16} {'ms/call':>10} {'ms/frame':>9} {'frames/s':>12} {'numpy f/s':>10} "
              f"{'speedup':>9} {'floor ms':>9} {'x floor':>8} {'max err':>9}")
    print(header)
    print("-" * len(header))
    for r in rows:
        print(f"{r['n']:>5} {r['batch']:>6} {r['method']:>16} {r['seconds'] * 1e3:>10.3f} "
              f"{r['seconds'] / r['batch'] * 1e3:>9.3f} {r['fps']:>12.1f} {r['numpy_fps']:>10.2f} "
              f"{r['speedup']:>8.0f}x {r['floor_seconds'] * 1e3:>9.3f} {r['x_floor']:>8.1f} {r['max_error']:>9.1e}")
    write_result(args.out, result)
    return result


if __name__ == "__main__":
    main()
