"""Steps/s of the tokenizer's training loop (``experiments.train_tokenizer``), variants side by side.

    python -m bench.bench_tokenizer_loop --config paper --frames 2048 --seconds 40 \\
        --variants "crop192:data.crop=192" "crop192-inline:data.crop=192 train.prefetch=0" \\
        --out runs/bench_tokenizer_loop.json

Each variant is ``label:key=value ...`` (overrides of the tokenizer config; ``label@module:...``
runs another module with the same command line, e.g. a copy of an earlier commit's trainer as the
baseline). Every variant trains from scratch in its own process on the same random uint8 frames
(``--data``, a NumPy file written once), for ``--seconds`` of training; the rate is taken between
its first and last log lines, so compilation is left out (``--seconds`` must leave room for
compilation and at least two lines: the paper config compiles for ~30-40 s on an H200). Prints a table (steps/s, frames/s, the
time the loop waited for data per step where the trainer logs it) and writes JSON. The train
step alone, without the loop, is ``bench.profile_gpu --parts tokenizer``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np


def parse_variant(spec: str):
    """``label[@module]:k=v k=v`` -> (label, module, [k=v, ...])."""
    head, _, sets = spec.partition(":")
    label, _, module = head.partition("@")
    if not label:
        raise ValueError(f"variant {spec!r} has no label")
    return label, module or "experiments.train_tokenizer", sets.split()


def loop_rate(metrics: list) -> dict:
    """Steps/s between the first and last JSONL lines (the first line comes after compilation)."""
    if len(metrics) < 2:
        return {"steps_per_s": None, "note": "fewer than two log lines"}
    a, b = metrics[0], metrics[-1]
    rate = (b["step"] - a["step"]) / max(b["elapsed_s"] - a["elapsed_s"], 1e-9)
    waits = [m["data_wait_ms"] for m in metrics[1:] if "data_wait_ms" in m]
    return {"steps_per_s": round(rate, 2), "steps": b["step"], "data_wait_ms": round(float(np.mean(waits)), 3)
            if waits else None, "final_loss": round(b["loss"], 4)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="small")
    ap.add_argument("--frames", type=int, default=512, help="random training frames")
    ap.add_argument("--seconds", type=float, default=20.0, help="training seconds per variant")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--log-every", type=int, default=50)
    ap.add_argument("--variants", nargs="+", default=["prefetch:train.prefetch=2", "inline:train.prefetch=0"])
    ap.add_argument("--out", default="runs/bench_tokenizer_loop.json")
    args = ap.parse_args(argv)

    from experiments.configs.tokenizer import get_config

    size = get_config(args.config)["model"]["image_size"]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        frames = os.path.join(tmp, "frames.npy")
        rng = np.random.default_rng(0)
        np.save(frames, rng.integers(0, 256, (args.frames, size, size, 3), dtype=np.uint8))
        for spec in args.variants:
            label, module, sets = parse_variant(spec)
            run = os.path.join(tmp, label)
            cmd = [sys.executable, "-m", module, "--config", args.config, "--out", run, "--data", frames,
                   "--set", f"train.time_limit_s={args.seconds}", "--set", f"train.batch_size={args.batch_size}",
                   "--set", f"train.log_every={args.log_every}", "--set", "train.eval_every=0",
                   "--set", "train.ckpt_every=1000000", "--set", "train.steps=1000000"]
            for kv in sets:
                cmd += ["--set", kv]
            t0 = time.time()
            proc = subprocess.run(cmd, capture_output=True, text=True)
            wall = time.time() - t0
            path = os.path.join(run, "metrics.jsonl")
            metrics = [json.loads(line) for line in open(path)] if os.path.exists(path) else []
            row = {"variant": label, "module": module, "sets": sets, "wall_s": round(wall, 1),
                   **loop_rate(metrics)}
            if proc.returncode or row.get("steps_per_s") is None:
                tail = (proc.stderr or proc.stdout).strip().splitlines()
                row["error"] = tail[-1][-300:] if tail else f"rc {proc.returncode}"
            row["frames_per_s"] = round(row["steps_per_s"] * args.batch_size, 1) if row.get("steps_per_s") else None
            rows.append(row)
            print(f"{label:28s} {row.get('steps_per_s')!s:>9s} steps/s  wait {row.get('data_wait_ms')!s:>8s} ms/step"
                  f"  {row.get('error', '')}", flush=True)

    import jax
    device = f"{jax.devices()[0].device_kind} ({jax.default_backend()})"
    print(f"\ntokenizer training loop, config {args.config}, batch {args.batch_size}, on {device}, "
          f"commit {os.environ.get('BENCH_COMMIT', 'unknown')}")
    print(f"{'variant':28s} {'steps/s':>9s} {'frames/s':>9s} {'wait ms':>8s} {'steps':>7s} {'loss':>8s}")
    for r in rows:
        print(f"{r['variant']:28s} {r.get('steps_per_s')!s:>9s} {r.get('frames_per_s')!s:>9s} "
              f"{r.get('data_wait_ms')!s:>8s} {r.get('steps')!s:>7s} {r.get('final_loss')!s:>8s}")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"device": device, "config": args.config, "batch_size": args.batch_size,
                   "commit": os.environ.get("BENCH_COMMIT"), "rows": rows}, f, indent=1)
    print(f"wrote {args.out}")
    return rows


if __name__ == "__main__":
    main()
