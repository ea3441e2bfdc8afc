"""Benchmark of the world model: training step and MaskGIT generation (cached and uncached).

  python -m bench.bench_world_model                       # paper config, on the default device
  python -m bench.bench_world_model --config tiny         # a CPU smoke run (well under a minute)
  python -m bench.bench_world_model --config demo --batch-sizes 8 --skip-generate --baseline-rev HEAD~1
                                                          # the demo model's CPU step vs an earlier commit
  python -m bench.bench_world_model --batch-sizes 4,8,16 --variants auto:einsum,xla:einsum --out wm.json

Training step = forward + backward + AdamW (one jitted, donated step), timed as the median of
``--repeats`` steps after ``--warmup`` steps, each ended by ``block_until_ready``. tokens/s counts
B·T·S video tokens per step; MFU = (6·params·tokens + 3·attention FLOPs) / step time / peak, with
the peak from ``--peak-tflops`` or a bf16 matmul measured in the same run (``--matmul-size``).
A batch that does not fit is reported as OOM and the run moves on. ``peak_gib`` is the device's
peak memory in use so far in the process (batch sizes run in ascending order).

Generation = ``generate`` of ``--gen-prompts`` prompts of ``--prompt-frames`` frames, ``--future-frames``
new frames, ``--maskgit-steps`` steps, temperature 0, greedy unmasking: ms per call, cached and not.
``--shared-prompt`` makes it the planner's call (one prompt for all rows, different future
actions) and times the cached call twice: prefilling every row (``shared_prompt=False``) and the
default ``shared_prompt="auto"``, which finds the rows equal and prefills one.

Variants ``spatial:temporal`` pick the attention back ends (``auto`` = cuDNN flash on a GPU in bf16,
``xla``, ``cudnn``, ``einsum``); ``--scan-layers 0`` unrolls the 24 layers, ``--remat 1`` remats blocks.
``--config demo`` is the model of ``experiments.train --config demo`` (4 layers x 128, 8x8 tokens).

``--baseline-rev REV`` measures the same thing again on commit REV in the same run (a temporary
``git worktree``; this script, run against REV's package and configs) and prints both side by side
with the speed-up: the "previous commit" baseline of a performance claim.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

import chronodreamer_jax
from chronodreamer_jax.model import WorldModelConfig, count_params, generate, init, loss_fn, train_flops
from chronodreamer_jax.model.config import DECODE_CACHES
from chronodreamer_jax.model.transformer import resolved_scan_unroll


def build_config(name: str, **overrides) -> WorldModelConfig:
    if name == "demo":
        from experiments.configs.world_model import get_config
        from experiments.train import build_model_config

        base = build_model_config(get_config("demo"))
    else:
        base = {"paper": WorldModelConfig.paper, "tiny": WorldModelConfig.tiny}[name]()
    return base.replace(**{k: v for k, v in overrides.items() if v is not None})


def _repo_root() -> str:
    return os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_baseline(rev: str, argv: list) -> dict:
    """This benchmark with the same arguments on commit ``rev``: its result dict (plus ``rev``, ``commit``).

    The commit is checked out into a temporary git worktree, and this file runs there as a script
    with the worktree first on the path, so the package and configs measured are ``rev``'s while
    the measurement code is the same as this run's.
    """
    root = _repo_root()
    commit = subprocess.run(["git", "rev-parse", "--short", rev], cwd=root, check=True, capture_output=True,
                            text=True).stdout.strip()
    with tempfile.TemporaryDirectory(prefix="bench_baseline_") as tmp:
        tree = os.path.join(tmp, "tree")
        subprocess.run(["git", "worktree", "add", "--detach", tree, commit], cwd=root, check=True,
                       capture_output=True, text=True)
        try:
            out = os.path.join(tmp, "baseline.json")
            env = dict(os.environ, PYTHONPATH=os.pathsep.join([tree, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
            print(f"\n=== baseline: commit {commit} ({rev}) ===", flush=True)
            subprocess.run([sys.executable, os.path.abspath(__file__), *argv, "--out", out], cwd=tree, env=env,
                           check=True)
            with open(out) as f:
                result = json.load(f)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", tree], cwd=root, capture_output=True)
    result["rev"], result["commit"] = rev, commit
    return result


def compare_rows(current: list, baseline: list, keys: tuple) -> list:
    """Rows of ``current`` matched to ``baseline`` on ``keys``: ms now, ms then, speed-up."""
    index = {tuple(r.get(k) for k in keys): r for r in baseline}
    rows = []
    for r in current:
        b = index.get(tuple(r.get(k) for k in keys))
        row = {k: r.get(k) for k in keys}
        row.update(ms=r.get("ms"), baseline_ms=b.get("ms") if b else None)
        if row["ms"] and row["baseline_ms"]:
            row["speedup"] = round(row["baseline_ms"] / row["ms"], 2)
        rows.append(row)
    return rows


def _argv_without_baseline(argv: list) -> list:
    """``argv`` minus ``--baseline-rev X`` and ``--out X`` (both forms, ``--opt X`` and ``--opt=X``)."""
    kept, skip = [], False
    for a in argv:
        if skip:
            skip = False
            continue
        if a in ("--baseline-rev", "--out"):
            skip = True
            continue
        if a.startswith(("--baseline-rev=", "--out=")):
            continue
        kept.append(a)
    return kept


def device_info() -> dict:
    dev = jax.devices()[0]
    return {"platform": dev.platform, "device_kind": dev.device_kind, "num_devices": jax.device_count(),
            "jax": jax.__version__, "python": platform.python_version()}


def _is_oom(err: Exception) -> bool:
    text = str(err)
    return any(s in text for s in ("RESOURCE_EXHAUSTED", "Out of memory", "out of memory", "OOM"))


def _timed(fn, warmup: int, repeats: int):
    """Median and min wall ms of ``fn()`` (each call ended by block_until_ready) after warm-up."""
    for _ in range(warmup):
        jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times), min(times)


def _memory_analysis(compiled) -> dict:
    """The compiled step's buffer sizes (GiB): temporaries (activations kept for the backward pass
    and scratch), arguments and outputs; {} where the back end does not report them."""
    try:
        ma = compiled.memory_analysis()
    except Exception:  # noqa: BLE001
        return {}
    if ma is None:
        return {}
    g = lambda n: round(getattr(ma, n, 0) / 2**30, 2)  # noqa: E731
    return {"temp_gib": g("temp_size_in_bytes"), "args_gib": g("argument_size_in_bytes"),
            "out_gib": g("output_size_in_bytes")}


def _peak_bytes():
    try:
        stats = jax.devices()[0].memory_stats() or {}
    except Exception:  # noqa: BLE001 - not every backend reports memory
        return None
    return stats.get("peak_bytes_in_use")


def measure_matmul_tflops(n: int, repeats: int = 10) -> float:
    """bf16 n×n×n matmul throughput in TFLOP/s on the default device (the MFU peak)."""
    a = jax.random.normal(jax.random.key(0), (n, n), jnp.bfloat16)
    b = jax.random.normal(jax.random.key(1), (n, n), jnp.bfloat16)
    f = jax.jit(lambda a, b: a @ b)
    ms, _ = _timed(lambda: f(a, b), warmup=3, repeats=repeats)
    return 2.0 * n**3 / (ms * 1e-3) / 1e12


def random_batch(cfg: WorldModelConfig, batch: int, key) -> dict:
    k1, k2, k3, k4 = jax.random.split(key, 4)
    shape = (batch, cfg.T, cfg.S)
    return {"video_tokens": jax.random.randint(k1, shape, 0, cfg.vocab_size),
            "contact_tokens": jax.random.randint(k2, shape, 0, cfg.vocab_size),
            "actions": jax.random.normal(k3, (batch, cfg.T, cfg.action_dim)),
            "joints": jax.random.normal(k4, (batch, cfg.T, cfg.num_joints))}


def build_train_step(cfg: WorldModelConfig, optimizer):
    def step(params, opt_state, batch, key):
        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, cfg, batch, key)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss
    # The compiler options of experiments.train's step (on the CPU: XLA's fusion emitters back on;
    # a --baseline-rev from before them has none).
    options = getattr(chronodreamer_jax, "cpu_fusion_compiler_options", dict)()
    return jax.jit(step, donate_argnums=(0, 1), compiler_options=options)


def bench_train(cfg: WorldModelConfig, batch: int, warmup: int, repeats: int, peak_tflops: float | None) -> dict:
    row = {"kind": "train", "batch": batch}
    try:
        params = init(jax.random.key(0), cfg)
        n_params = count_params(params)
        optimizer = optax.adamw(1e-4, b1=0.9, b2=0.95, weight_decay=0.05)
        opt_state = optimizer.init(params)
        data = random_batch(cfg, batch, jax.random.key(1))
        step = build_train_step(cfg, optimizer)
        t0 = time.perf_counter()
        compiled = step.lower(params, opt_state, data, jax.random.key(2)).compile()
        row["compile_s"] = round(time.perf_counter() - t0, 2)
        row.update(_memory_analysis(compiled))
        state = {"p": params, "o": opt_state, "i": 0}
        del params, opt_state

        def one():
            state["i"] += 1
            state["p"], state["o"], loss = compiled(state["p"], state["o"], data, jax.random.key(state["i"]))
            return loss

        ms, ms_min = _timed(one, warmup, repeats)
        loss = float(one())
        flops = train_flops(cfg, batch, n_params)
        row.update(ms=round(ms, 3), ms_min=round(ms_min, 3), tokens_per_s=round(flops["tokens"] / (ms * 1e-3)),
                   model_tflops=round(flops["model_flops"] / (ms * 1e-3) / 1e12, 2), loss=round(loss, 4))
        if peak_tflops:
            row["mfu"] = round(flops["model_flops"] / (ms * 1e-3) / (peak_tflops * 1e12), 4)
            row["mfu_exact_flops"] = round(flops["exact_flops"] / (ms * 1e-3) / (peak_tflops * 1e12), 4)
        peak = _peak_bytes()
        if peak is not None:
            row["peak_gib"] = round(peak / 2**30, 2)
        row["status"] = "ok" if np.isfinite(loss) else "non-finite loss"
    except Exception as err:  # noqa: BLE001 - OOM (or a back end refusing a shape): report, move on
        row["status"] = "OOM" if _is_oom(err) else f"error: {type(err).__name__}: {str(err)[:300]}"
        if row["status"] == "OOM":  # what could not be allocated, for the table's readers
            row["error"] = " ".join(str(err).split())[:400]
            print(f"  OOM at batch {batch}: {row['error'][:300]}", flush=True)
    finally:
        state = None  # noqa: F841 - drop device buffers before the next batch size
        gc.collect()
    return row


def bench_generate(cfg: WorldModelConfig, prompts: int, prompt_frames: int, future_frames: int, steps: int,
                   cached: bool, warmup: int, repeats: int, shared_prompt=None) -> dict:
    """``shared_prompt`` None: distinct random prompts; False / "auto" / True: one prompt in every
    row, passed to ``generate`` with that ``shared_prompt`` (True: its keys/values kept once)."""
    row = {"kind": "generate", "cached": cached, "prompts": prompts, "prompt_frames": prompt_frames,
           "future_frames": future_frames, "maskgit_steps": steps}
    if shared_prompt is not None:
        row["prefill"] = {"auto": "once (auto)", True: "once, kept apart (True)"}.get(shared_prompt, "every row")
    try:
        params = init(jax.random.key(0), cfg)
        rng = np.random.default_rng(0)
        rows = 1 if shared_prompt is not None else prompts
        video = jnp.asarray(rng.integers(0, cfg.vocab_size, (rows, prompt_frames, cfg.S)), jnp.int32)
        joints = jnp.asarray(rng.normal(size=(rows, prompt_frames, cfg.num_joints)), jnp.float32)
        actions = rng.normal(size=(prompts, prompt_frames + future_frames, cfg.action_dim)).astype(np.float32)
        if shared_prompt is not None:  # the planner's candidates: one history, their own futures
            video, joints = (jnp.broadcast_to(x, (prompts,) + x.shape[1:]) for x in (video, joints))
            actions[:, :prompt_frames] = actions[:1, :prompt_frames]
        actions = jnp.asarray(actions)
        kw = dict(num_frames=future_frames, maskgit_steps=steps, temperature=0.0, unmask_mode="greedy", cached=cached)
        if shared_prompt is not None and cached:
            kw["shared_prompt"] = shared_prompt
        if getattr(cfg, "contact_input", False):  # (getattr: a --baseline-rev older than the option)
            kw["prompt_contact"] = jnp.broadcast_to(jnp.asarray(rng.integers(0, cfg.vocab_size, (rows,) + video.shape[1:]),
                                                                jnp.int32), video.shape)
        call = lambda: generate(params, cfg, video, joints, actions, jax.random.key(3), **kw)  # noqa: E731
        t0 = time.perf_counter()
        out = jax.block_until_ready(call())
        row["compile_s"] = round(time.perf_counter() - t0, 2)
        ms, ms_min = _timed(call, warmup, repeats)
        passes = future_frames * steps  # full-sequence forwards (uncached) / frame-passes per frame (cached)
        row.update(ms=round(ms, 3), ms_min=round(ms_min, 3), ms_per_model_call=round(ms / passes, 3))
        row["_tokens"] = np.asarray(out["video_tokens"])  # dropped from the JSON
        row["status"] = "ok"
    except Exception as err:  # noqa: BLE001
        row["status"] = "OOM" if _is_oom(err) else f"error: {type(err).__name__}: {str(err)[:300]}"
    finally:
        gc.collect()
    return row


def _fmt(v):
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:,.4g}" if abs(v) < 1 else f"{v:,.1f}"
    if isinstance(v, int) and not isinstance(v, bool):
        return f"{v:,}"
    return str(v)


def print_table(rows, cols):
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        print("| " + " | ".join(_fmt(r.get(c)) for c in cols) + " |")


def main(args) -> dict:
    if args.compile_cache:
        jax.config.update("jax_compilation_cache_dir", args.compile_cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    info = device_info()
    print(f"device: {info['device_kind']} ({info['platform']}, {info['num_devices']} device(s)); "
          f"jax {info['jax']}; python {info['python']}", flush=True)
    on_cpu = info["platform"] == "cpu"
    if args.config == "paper" and on_cpu:
        print("warning: the paper config on a CPU is very slow; use --config tiny for a smoke run", flush=True)
    tiny = args.config == "tiny"
    batch_sizes = sorted(int(b) for b in (args.batch_sizes or ("2" if tiny else "8" if args.config == "demo" else "4,8,16")).split(",") if b)
    warmup = args.warmup if args.warmup is not None else (1 if tiny else 3)
    repeats = args.repeats if args.repeats is not None else (5 if tiny else 10)
    peak = args.peak_tflops
    peak_source = "given" if peak else None
    if not peak and args.matmul_size != 0:
        n = args.matmul_size or (512 if on_cpu else 8192)
        peak = measure_matmul_tflops(n)
        peak_source = f"measured bf16 {n}^3 matmul"
        print(f"peak: {peak:.1f} TFLOP/s ({peak_source})", flush=True)

    result = {"device": info, "config": args.config, "peak_tflops": peak, "peak_source": peak_source,
              "train": [], "generate": []}
    for variant in args.variants.split(","):
        spatial, temporal = variant.split(":")
        cfg = build_config(args.config, spatial_attn_impl=spatial, temporal_attn_impl=temporal, dtype=args.dtype,
                           scan_layers=None if args.scan_layers is None else bool(args.scan_layers),
                           remat=None if args.remat is None else bool(args.remat), remat_policy=args.remat_policy,
                           attn_pad_multiple=args.attn_pad,
                           lean_activations=None if args.lean_activations is None else bool(args.lean_activations),
                           decode_cache=args.decode_cache)
        n_params = count_params(jax.eval_shape(lambda k: init(k, cfg), jax.random.key(0)))
        result["num_params"] = n_params
        unroll = f" x{resolved_scan_unroll(cfg)}" if cfg.scan_layers else ""
        print(f"\nconfig {args.config} [{variant}, {cfg.dtype}, scan_layers={cfg.scan_layers}{unroll}, "
              f"remat={cfg.remat}{'/' + cfg.remat_policy if cfg.remat else ''}]: "
              f"{n_params:,} parameters (L={cfg.num_layers}, D={cfg.d_model}, T={cfg.T}, S={cfg.S})", flush=True)
        if not args.skip_train:
            for b in batch_sizes:
                row = bench_train(cfg, b, warmup, repeats, peak)
                row["variant"] = variant
                row["remat"] = cfg.remat_policy if cfg.remat else "off"
                result["train"].append(row)
                print(f"  train batch {b}: {row.get('ms', '-')} ms, {row.get('tokens_per_s', '-')} tokens/s, "
                      f"MFU {row.get('mfu', '-')}, {row['status']}", flush=True)
        if not args.skip_generate:
            Th = args.prompt_frames or cfg.num_history_frames
            Tf = args.future_frames or (cfg.T - Th)
            prompts = args.gen_prompts or (2 if tiny else 8)
            runs = [(False, None), (True, None)] if not args.shared_prompt else \
                [(False, False), (True, False), (True, "auto"), (True, True)]
            for cached, shared in runs:
                row = bench_generate(cfg, prompts, Th, Tf, args.maskgit_steps, cached, warmup, repeats,
                                     shared_prompt=shared)
                row["variant"] = variant
                row["decode_cache"] = cfg.decode_cache if cached else None
                result["generate"].append(row)
                prefill = "" if shared is None else " prefill " + row["prefill"]
                print(f"  generate cached={cached}{prefill}: {row.get('ms', '-')} ms/call, {row['status']}", flush=True)

    for variant in args.variants.split(","):
        ok = [r for r in result["generate"] if r["status"] == "ok" and r["variant"] == variant]
        uncached = next((r for r in ok if not r["cached"]), None)
        for r in [r for r in ok if r["cached"]] if uncached is not None else []:
            agree = float(np.mean(r["_tokens"] == uncached["_tokens"]))
            r["speedup_vs_uncached"] = round(uncached["ms"] / r["ms"], 2)
            r["token_agreement_vs_uncached"] = round(agree, 4)
            print(f"[{variant}{', prefill ' + r['prefill'] if 'prefill' in r else ''}] cached speed-up: "
                  f"{uncached['ms'] / r['ms']:.1f}x; token agreement with uncached: {agree:.2%} (exact in fp32; "
                  "bf16 rounding differs between the two paths)")
    print("\nTraining step (forward + backward + AdamW):")
    print_table(result["train"], ["variant", "remat", "batch", "ms", "tokens_per_s", "mfu", "model_tflops",
                                  "peak_gib", "temp_gib", "compile_s", "status"])
    print("\nGeneration (greedy unmasking, temperature 0; ms per generate call):")
    print_table(result["generate"], ["variant", "cached"] + (["prefill"] if args.shared_prompt else []) +
                ["prompts", "prompt_frames", "future_frames",
                                     "maskgit_steps", "ms", "ms_per_model_call", "speedup_vs_uncached", "compile_s", "status"])
    for r in result["generate"]:
        r.pop("_tokens", None)
    if args.baseline_rev:
        base = run_baseline(args.baseline_rev, _argv_without_baseline(args.argv))
        result["baseline"] = base
        result["vs_baseline"] = {
            "train": compare_rows(result["train"], base["train"], ("variant", "batch")),
            "generate": compare_rows(result["generate"], base["generate"], ("variant", "cached")),
        }
        label = f"baseline = commit {base['commit']} ({args.baseline_rev}), same run, same machine"
        if result["vs_baseline"]["train"]:
            print(f"\nTraining step, this tree vs {label}:")
            print_table(result["vs_baseline"]["train"], ["variant", "batch", "ms", "baseline_ms", "speedup"])
        if result["vs_baseline"]["generate"]:
            print(f"\nGeneration, this tree vs {label}:")
            print_table(result["vs_baseline"]["generate"], ["variant", "cached", "ms", "baseline_ms", "speedup"])
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)
        print(f"wrote {args.out}")
    return result


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", choices=("paper", "tiny", "demo"), default="paper")
    p.add_argument("--batch-sizes", default=None, help="comma list (default 4,8,16; tiny: 2)")
    p.add_argument("--variants", default="auto:einsum", help="comma list of spatial:temporal attention impls")
    p.add_argument("--dtype", default=None, help="compute dtype (default: the config's, bf16 for paper)")
    p.add_argument("--scan-layers", type=int, choices=(0, 1), default=None)
    p.add_argument("--remat", type=int, choices=(0, 1), default=None)
    p.add_argument("--lean-activations", type=int, choices=(0, 1), default=None,
                   help="LayerNorm/GELU keeping only their inputs for the backward pass (default: the config's)")
    p.add_argument("--attn-pad", type=int, default=None,
                   help="pad the spatial sequence to a multiple of this for cuDNN (0: unpadded; default 64)")
    p.add_argument("--decode-cache", choices=DECODE_CACHES, default=None,
                   help="cached generate's decode_cache (default: the config's, 'exact'); 'last_step' runs "
                        "one frame-pass fewer per frame, an approximation")
    p.add_argument("--remat-policy", choices=("nothing", "dots", "attention"), default=None,
                   help="what a remat block keeps (default: the config's, 'nothing')")
    p.add_argument("--warmup", type=int, default=None, help="untimed calls after compiling (default 3; tiny: 1)")
    p.add_argument("--repeats", type=int, default=None, help="timed calls, median reported (default 10; tiny: 5)")
    p.add_argument("--peak-tflops", type=float, default=None, help="MFU peak; default: measure a bf16 matmul")
    p.add_argument("--matmul-size", type=int, default=None, help="n of the n^3 peak matmul (0: skip MFU)")
    p.add_argument("--gen-prompts", type=int, default=None, help="default 8 (tiny: 2)")
    p.add_argument("--prompt-frames", type=int, default=None, help="default T_h of the config (8)")
    p.add_argument("--future-frames", type=int, default=None, help="default T - T_h (8)")
    p.add_argument("--maskgit-steps", type=int, default=2)
    p.add_argument("--shared-prompt", action="store_true",
                   help="one prompt for all rows (the planner's call); cached timed prefilling every row and once")
    p.add_argument("--skip-train", action="store_true")
    p.add_argument("--skip-generate", action="store_true")
    p.add_argument("--compile-cache", default=None, help="persistent jax compilation cache directory")
    p.add_argument("--out", default=None, help="write the results as JSON here")
    p.add_argument("--baseline-rev", default=None,
                   help="also measure git commit REV (same arguments, same run) and print the speed-up")
    args = p.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    return args


if __name__ == "__main__":
    main(parse_args())
    sys.exit(0)
