"""Data-parallel scaling of the world-model training loop: 1 device against n (issue 8).

    python -m bench.bench_scaling --config paper --per-device-batch 16 --steps 30 --out OUT
    XLA_FLAGS=--xla_force_host_platform_device_count=8 python -m bench.bench_scaling --config tiny \
        --per-device-batch 2 --steps 12 --log-every 4 --out runs/scaling_cpu      # a CPU check

For each device count (``--devices``, default 1 and all), ``experiments.train.train`` runs on
synthetic tokens with global batch = per-device batch x devices (data parallel; ``--fsdp`` also
shards parameters and optimizer state). Reported per count: median seconds per logged step after
the first window (compile excluded), tokens/s, scaling efficiency (tokens/s on n over n x tokens/s
on 1), peak memory per device, and the loss after the same number of tokens (the 1-device run
takes n times as many steps of its smaller batch, so the two agree only within the noise of the
optimisation). The exact check: ``--loss-check-steps`` steps of global batch n (one window per
device) on 1 device and on n must give the same losses to float rounding. Then the n-device
run's last checkpoint is restored onto one accelerator and onto the CPU (orbax reshards) and
compared with the parameters as saved.
Prints a table; ``--out`` also gets ``scaling.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile

import jax
import numpy as np


def _peak_gib(devices) -> list:
    out = []
    for d in devices:
        try:
            stats = d.memory_stats() or {}
        except Exception:  # noqa: BLE001 - not every backend reports memory
            stats = {}
        peak = stats.get("peak_bytes_in_use")
        out.append(None if peak is None else round(peak / 2**30, 2))
    return out


def run_count(config_name: str, n: int, per_device_batch: int, steps: int, log_every: int, fsdp: bool,
              out_dir: str) -> dict:
    from experiments.configs.world_model import get_config
    from experiments.train import train

    config = get_config(config_name)
    config["data"].update(source="synthetic", prefetch=2, holdout_every=0)
    config["train"].update(batch_size=per_device_batch * n, steps=steps, log_every=log_every,
                           ckpt_every=steps, max_to_keep=1, time_limit_s=0.0)
    config["mesh"].update(data=n, param_sharding=fsdp)
    devices = jax.devices()[:n]
    summary = train(config, out_dir, devices=devices, progress=False)
    with open(os.path.join(out_dir, "metrics.jsonl")) as f:
        records = [json.loads(line) for line in f]
    timed = [r["step_s"] for r in records[1:]] or [r["step_s"] for r in records]  # first window: compile
    step_s = statistics.median(timed)
    tokens_per_step = summary["tokens_per_step"]
    return {"devices": n, "global_batch": per_device_batch * n, "steps": summary["step"],
            "step_s": round(step_s, 4), "tokens_per_s": round(tokens_per_step / step_s),
            "tokens_seen": tokens_per_step * summary["step"], "final_loss": summary["losses"][-1][1],
            "losses": summary["losses"], "peak_gib_per_device": _peak_gib(devices),
            "data_wait_s": round(statistics.median(r["data_wait_s"] for r in records), 6), "run": out_dir}


def restore_on(run_dir: str, device=None) -> dict:
    """The run's latest checkpoint's parameters, every array on ``device`` (orbax reshards), or with
    the shardings they were saved with (``None``: the saving run's devices must be present)."""
    import orbax.checkpoint as ocp

    from chronodreamer_jax import train_utils

    manager = train_utils.build_checkpoint_manager(os.path.join(run_dir, "checkpoints"), max_to_keep=None)
    step = manager.latest_step()
    if device is None:
        target = ocp.args.StandardRestore()
    else:
        meta = manager.item_metadata(step)["state"]
        sharding = jax.sharding.SingleDeviceSharding(device)
        target = ocp.args.StandardRestore(jax.tree_util.tree_map(
            lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=sharding), meta))
    restored = manager.restore(step, args=ocp.args.Composite(state=target))
    manager.close()
    return restored["state"]["params"]


def params_match(a, b) -> float:
    """Largest absolute difference between two parameter trees (NaN if the structures differ)."""
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    if len(la) != len(lb):
        return float("nan")
    return max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)))) for x, y in zip(la, lb))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", default="paper", help="experiments.train config: paper | demo | tiny")
    p.add_argument("--devices", default=None, help="comma list of device counts (default: 1 and all)")
    p.add_argument("--per-device-batch", type=int, default=16)
    p.add_argument("--steps", type=int, default=30, help="steps of the n-device run; the 1-device run for the "
                   "loss comparison takes n times as many")
    p.add_argument("--log-every", type=int, default=5)
    p.add_argument("--fsdp", action="store_true", help="also shard parameters and optimizer state")
    p.add_argument("--loss-check-steps", type=int, default=3,
                   help="steps of the same-global-batch loss check on 1 and n devices (0: skip)")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    import logging

    logging.getLogger("absl").setLevel(logging.ERROR)  # orbax's notes on unrestored items (meta)
    total = jax.device_count()
    counts = [int(c) for c in args.devices.split(",")] if args.devices else sorted({1, total})
    if max(counts) > total:
        raise SystemExit(f"asked for {max(counts)} devices, {total} available")
    n_max = max(counts)
    print(f"{total} x {jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}; config "
          f"{args.config}, per-device batch {args.per_device_batch}, fsdp {args.fsdp}", flush=True)
    root = args.out or tempfile.mkdtemp(prefix="scaling_")
    os.makedirs(root, exist_ok=True)
    rows = {}
    for n in counts:
        # Equal tokens: every run sees n_max x steps x per-device batch windows of tokens.
        steps = args.steps * n_max // n
        rows[n] = run_count(args.config, n, args.per_device_batch, steps, args.log_every * n_max // n, args.fsdp,
                            os.path.join(root, f"n{n}"))
        print(f"  {n} device(s): {rows[n]['step_s']} s/step, {rows[n]['tokens_per_s']:,} tokens/s, "
              f"loss {rows[n]['final_loss']:.4f} after {rows[n]['tokens_seen']:,} tokens", flush=True)
    loss_check = {}
    if n_max > 1 and args.loss_check_steps:
        k = args.loss_check_steps
        try:
            # One window per device, so that the whole global batch fits on one device too.
            one = run_count(args.config, 1, n_max, k, 1, args.fsdp, os.path.join(root, "check1"))
            many = run_count(args.config, n_max, 1, k, 1, args.fsdp, os.path.join(root, "checkn"))
            a, b = np.array([l for _, l in one["losses"]]), np.array([l for _, l in many["losses"]])
            loss_check = {"steps": k, "global_batch": n_max, "losses_1": a.tolist(),
                          f"losses_{n_max}": b.tolist(), "max_abs_diff": float(np.max(np.abs(a - b)))}
            print(f"  same global batch, {k} steps, 1 vs {n_max} devices: losses differ by at most "
                  f"{loss_check['max_abs_diff']:.2e}", flush=True)
        except Exception as err:  # noqa: BLE001 - the whole batch may not fit on one device
            loss_check = {"error": f"{type(err).__name__}: {str(err)[:300]}"}
            print(f"  same-global-batch loss check skipped: {loss_check['error']}", flush=True)
    base = rows.get(1)
    for n, r in rows.items():
        r["scaling_efficiency"] = round(r["tokens_per_s"] / (n * base["tokens_per_s"]), 4) if base else None
    restore = {}
    if n_max > 1:
        run = rows[n_max]["run"]
        saved = restore_on(run)  # as saved: over the n devices
        cpu = jax.devices("cpu")[0]
        one = restore_on(run, jax.devices()[0])
        restore = {"on_one_device_max_abs_diff": params_match(saved, one),
                   "one_device": str(one["blocks"]["ffn_in"]["kernel"].sharding),
                   "on_cpu_max_abs_diff": params_match(saved, restore_on(run, cpu)), "cpu_device": str(cpu),
                   "saved_sharding": str(saved["blocks"]["ffn_in"]["kernel"].sharding)}
        ok = restore["on_cpu_max_abs_diff"] == 0.0 and restore["on_one_device_max_abs_diff"] == 0.0
        print(f"  checkpoint of the {n_max}-device run restored on one device and on the CPU: "
              f"{'identical' if ok else 'DIFFERENT: ' + str(restore)}", flush=True)
    print("\n| devices | global batch | s/step | tokens/s | scaling efficiency | peak GiB/device | loss at equal tokens |")
    print("|---|---|---|---|---|---|---|")
    for n, r in rows.items():
        peak = max((g for g in r["peak_gib_per_device"] if g is not None), default=None)
        print(f"| {n} | {r['global_batch']} | {r['step_s']} | {r['tokens_per_s']:,} | {r['scaling_efficiency']} | "
              f"{peak if peak is not None else '-'} | {r['final_loss']:.4f} |")
    result = {"device_kind": jax.devices()[0].device_kind, "backend": jax.default_backend(), "jax": jax.__version__,
              "config": args.config, "per_device_batch": args.per_device_batch, "fsdp": args.fsdp,
              "rows": list(rows.values()), "restore": restore, "loss_check": loss_check, "commit": os.environ.get("BENCH_COMMIT")}
    with open(os.path.join(root, "scaling.json"), "w") as f:
        json.dump(result, f, indent=1)
    return result


if __name__ == "__main__":
    main()
