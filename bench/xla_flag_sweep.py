"""XLA compiler flags, and alternative source trees, against the baseline: one process each.

    python -m bench.xla_flag_sweep --workload plan \\
        --variant "blk=--xla_gpu_experimental_enable_fusion_block_level_rewriter=true" \\
        --tree layout=.ab/layout --out OUT_DIR

Each variant runs the workload in a fresh Python process (XLA reads ``XLA_FLAGS`` once, when its
back end starts; a flag that crashes the compiler costs only its own row), with the flags added to
the environment's ``XLA_FLAGS``. A ``--wm LABEL=field:value,...`` variant replaces world-model config fields;
a ``--rollout LABEL=keyword:value,...`` variant passes keywords to the plan workload's ``make_rollout``
(e.g. ``args=weights_as_arguments:true``). A ``--tree LABEL=DIR`` variant imports ``chronodreamer_jax`` from
``DIR`` instead (the rows' "package" says which was imported; e.g. an older commit's package, ``git archive REV chronodreamer_jax | tar -x -C
DIR``). Options given the same label make one variant, e.g. a config field with the flag it needs:
``--wm 'lt=gelu:tanh' --variant 'lt=--xla_gpu_enable_cublaslt=true'``. The baseline ("base",
nothing added) runs first and again last, so that drift of the machine over the sweep shows in the
table.

Workloads (paper configs, random weights: the speed does not depend on them):

- ``plan``: issue 7's planning step with the contact judge (8 candidates x 8 future frames x 2
  MaskGIT steps, splats decoded; ``bench.profile_gpu.time_plan_step``), and the rollout alone.
- ``generate``: the peer's call (8 distinct prompts of 8 frames, 8 new frames, 2 MaskGIT steps,
  greedy, cached; ``bench.bench_world_model.bench_generate``).
- ``train``: the train step (forward, backward, AdamW) at ``--train-batch``, lean activations,
  rematerialised with ``remat_policy="attention"`` (the paper training config's).

``--compile-cache DIR`` shares jax's persistent compilation cache among the children: the baseline
run again (and any program a sweep before it compiled on the same machine) is loaded instead of
compiled, ~45 s less per such row at the paper config, and runs the very kernels of the first
run (XLA's autotuning choices included), so that its row shows only the machine's drift.

Every variant's outputs are compared with the baseline's: the largest splat difference (plan), the
share of equal tokens (generate), the loss (train). Prints a table after each variant and writes
``sweep.json`` into ``--out`` after each variant, so a call cut off by its time limit keeps the rows
it measured.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time

import numpy as np

WORKLOADS = ("plan", "generate", "train")


def run_workload(workload: str, out_npy: str, *, decode_cache: str | None, train_batch: int, repeats: int,
                 smoke: bool, wm_overrides: dict | None = None, rollout_kwargs: dict | None = None) -> dict:
    """The child's work: one workload in this process, its timings as a dict; its outputs (splats,
    tokens or the loss) saved to ``out_npy`` for the parent's comparison."""
    import jax

    import chronodreamer_jax
    from chronodreamer_jax.model import WorldModelConfig

    overrides = {**({"decode_cache": decode_cache} if decode_cache else {}), **(wm_overrides or {})}
    wm_cfg = (WorldModelConfig.tiny().replace(T=16) if smoke else WorldModelConfig.paper()).replace(**overrides)
    row = {"device": jax.devices()[0].device_kind, "jax": jax.__version__,
           "package": os.path.relpath(os.path.dirname(os.path.dirname(os.path.abspath(chronodreamer_jax.__file__))))}
    t0 = time.perf_counter()
    if workload == "plan":
        from bench.bench_world_model import _timed
        from bench.profile_gpu import rollout_case, time_plan_step
        from chronodreamer_jax.planner.rollout import make_rollout

        models, (hist, joints, acts, cands) = rollout_case(smoke, overrides)
        rollout, _ = make_rollout(models, num_frames=8, maskgit_steps=2, unmask_mode="greedy", decode_rgb=False,
                                  **(rollout_kwargs or {}))
        call = lambda: rollout(jax.random.key(2), hist, joints, acts, cands)  # noqa: E731
        splats = np.asarray(jax.block_until_ready(call())[1])
        row["compile_s"] = round(time.perf_counter() - t0, 2)
        row["rollout_ms"] = round(float(_timed(call, 0, repeats)[0]), 3)
        step = time_plan_step(rollout, hist, joints, acts, cands.shape[:2], "plan_step", steps=repeats)
        row["ms"] = step["wall_ms"]
        row["judge_and_copy_ms"] = step["judge_and_copy_ms"]
        np.save(out_npy, splats)
    elif workload == "generate":
        from bench.bench_world_model import bench_generate

        r = bench_generate(wm_cfg, 2 if smoke else 8, 8, 8, 2, cached=True, warmup=2, repeats=repeats)
        if r["status"] != "ok":
            raise RuntimeError(r["status"])
        row.update(ms=r["ms"], compile_s=r["compile_s"])
        np.save(out_npy, r["_tokens"])
    elif workload == "train":
        from bench.bench_world_model import bench_train

        cfg = wm_cfg.replace(remat=True, remat_policy="attention", lean_activations=True)
        r = bench_train(cfg, train_batch, warmup=2, repeats=repeats, peak_tflops=None)
        if r["status"] != "ok":
            raise RuntimeError(r["status"])
        row.update(ms=r["ms"], compile_s=r["compile_s"], tokens_per_s=r["tokens_per_s"], loss=r["loss"],
                   peak_gib=r.get("peak_gib"))
        np.save(out_npy, np.asarray([r["loss"]]))
    else:
        raise ValueError(f"unknown workload {workload!r}; known: {WORKLOADS}")
    return row


def parse_pairs(items: list, what: str) -> list:
    """``["label=value", ...]`` -> ``[(label, value), ...]``; a missing ``=`` or a repeated label is an error."""
    pairs, seen = [], set()
    for item in items or []:
        label, sep, value = item.partition("=")
        if not sep or not label:
            raise SystemExit(f"--{what} {item!r}: expected LABEL=VALUE")
        if label in seen or label == "base":
            raise SystemExit(f"--{what} {item!r}: label {label!r} repeated or reserved")
        seen.add(label)
        pairs.append((label, value))
    return pairs


def parse_overrides(spec: str, what: str = "wm") -> dict:
    """``"decode_frame_groups:2,decode_cache:last_step"`` -> a dict of fields, values parsed as JSON
    where they parse (ints, floats, booleans) and kept as strings otherwise."""
    out = {}
    for item in spec.split(","):
        field, sep, value = item.partition(":")
        if not sep or not field:
            raise SystemExit(f"--{what} {spec!r}: expected field:value,...")
        try:
            out[field] = json.loads(value)
        except json.JSONDecodeError:
            out[field] = value
    return out


def compare(workload: str, base, other) -> dict:
    """How far a variant's outputs are from the baseline's (the same function: only roundings differ)."""
    if base is None or other is None:
        return {}
    if workload == "plan":
        return {"max_abs_splat_diff": float(np.max(np.abs(base.astype(np.float32) - other.astype(np.float32))))}
    if workload == "generate":
        return {"token_agreement": float(np.mean(base == other))}
    return {"loss_diff": float(abs(base[0] - other[0]))}


def print_table(rows: list) -> None:
    cols = ("label", "status", "ms", "vs_base", "rollout_ms", "tokens_per_s", "compile_s", "max_abs_splat_diff",
            "token_agreement", "loss_diff")
    cols = [c for c in cols if any(c in r for r in rows)]
    fmt = lambda v: f"{v:.4g}" if isinstance(v, float) else str(v)  # noqa: E731
    # (a failure's message is in the JSON and printed above the table)
    cells = [[fmt(r.get(c, ""))[:40] for c in cols] for r in rows]
    widths = [max(len(c), *(len(x[i]) for x in cells)) for i, c in enumerate(cols)]
    print("\n" + "  ".join(c.ljust(w) for c, w in zip(cols, widths)))
    for x in cells:
        print("  ".join(v.ljust(w) for v, w in zip(x, widths)), flush=True)


def sweep(args) -> dict:
    # (label, XLA flags, tree, world-model overrides, make_rollout keywords). One label given to
    # several options is one variant with all of them (e.g. a config field that only pays with a
    # flag: --wm 'lt=gelu:tanh' --variant 'lt=--xla_gpu_enable_cublaslt=true').
    merged = {}
    for slot, pairs in ((2, [(lbl, path) for lbl, path in parse_pairs(args.tree, "tree")]),
                        (3, [(lbl, parse_overrides(spec)) for lbl, spec in parse_pairs(args.wm, "wm")]),
                        (4, [(lbl, parse_overrides(spec, "rollout")) for lbl, spec in parse_pairs(args.rollout, "rollout")]),
                        (1, parse_pairs(args.variant, "variant"))):
        for label, value in pairs:
            merged.setdefault(label, [label, "", None, None, None])[slot] = value
    variants = [("base", "", None, None, None)] + [tuple(v) for v in merged.values()]
    if args.rollout and args.workload != "plan":
        raise SystemExit("--rollout: make_rollout keywords apply to --workload plan only")
    for label, _, path, _, _ in variants:
        if path is not None and not os.path.isdir(os.path.join(path, "chronodreamer_jax")):
            raise SystemExit(f"--tree {label}={path}: no chronodreamer_jax package in {path}")
    if args.base_again:
        variants.append(("base (again)", "", None, None, None))
    env_flags = os.environ.get("XLA_FLAGS", "")
    result = {"workload": args.workload, "env_xla_flags": env_flags, "rows": []}
    with tempfile.TemporaryDirectory(prefix="xla_sweep_") as scratch:  # the children's outputs (MBs each)
        return _run_variants(args, variants, result, scratch, env_flags)


def _run_variants(args, variants: list, result: dict, scratch: str, env_flags: str) -> dict:
    outputs = {}
    deadline = time.monotonic() + args.until_s if args.until_s else None
    for i, (label, flags, tree, overrides, rollout_kwargs) in enumerate(variants):
        row = {"label": label, "xla_flags": flags, "tree": tree, "wm_overrides": overrides,
               "rollout_kwargs": rollout_kwargs}
        left = deadline - time.monotonic() if deadline else None
        if left is not None and left < args.min_left_s:
            row["status"] = f"not run ({left:.0f} s left of --until-s)"
            result["rows"].append(row)
            continue
        npy = os.path.join(scratch, f"{i}.npy")
        child_json = os.path.join(scratch, f"{i}.json")
        cmd = [sys.executable, "-m", "bench.xla_flag_sweep", "--child", args.workload, "--child-out", child_json,
               "--child-npy", npy, "--train-batch", str(args.train_batch), "--repeats", str(args.repeats)]
        cmd += (["--decode-cache", args.decode_cache] if args.decode_cache else []) + (["--smoke"] if args.smoke else [])
        cmd += ["--child-tree", tree] if tree else []
        cmd += ["--child-wm", json.dumps(overrides)] if overrides else []
        cmd += ["--child-rollout", json.dumps(rollout_kwargs)] if rollout_kwargs else []
        env = dict(os.environ, XLA_FLAGS=" ".join(f for f in (env_flags, flags) if f))
        if args.compile_cache:  # jax's persistent cache: keyed by the program, the flags and the options
            env.update(JAX_COMPILATION_CACHE_DIR=os.path.abspath(args.compile_cache),
                       JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
        timeout = args.child_timeout_s if left is None else max(1.0, min(args.child_timeout_s, left - 5))
        print(f"\n== {label}: XLA_FLAGS={env['XLA_FLAGS']!r}{f' tree={tree}' if tree else ''}"
              f"{f' world model {overrides}' if overrides else ''}"
              f"{f' make_rollout {rollout_kwargs}' if rollout_kwargs else ''}", flush=True)
        t0 = time.perf_counter()
        try:
            proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
            if proc.returncode == 0 and os.path.exists(child_json):
                with open(child_json) as f:
                    row.update(json.load(f), status="ok")
            else:
                tail = (proc.stderr or proc.stdout).strip().splitlines()[-6:]
                row["status"] = f"failed (rc {proc.returncode}): " + " | ".join(tail)[-600:]
        except subprocess.TimeoutExpired:
            row["status"] = f"timed out after {timeout:.0f} s"
        row["wall_s"] = round(time.perf_counter() - t0, 1)
        if row["status"] == "ok":
            if label == "base":  # the only outputs kept: every other variant is compared with them
                outputs["base"] = np.load(npy)
            base = result["rows"][0] if result["rows"] and result["rows"][0].get("status") == "ok" else None
            if base is not None and label != "base":
                row["vs_base"] = round(row["ms"] / base["ms"], 4)
                row.update(compare(args.workload, outputs.get("base"), np.load(npy)))
            os.remove(npy)
        else:
            print(f"   {row['status']}", flush=True)
        result["rows"].append(row)
        print_table(result["rows"])
        if args.out:
            os.makedirs(args.out, exist_ok=True)
            with open(os.path.join(args.out, "sweep.json"), "w") as f:
                json.dump(result, f, indent=1)
    return result


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--workload", choices=WORKLOADS, default="plan")
    p.add_argument("--variant", action="append", help="LABEL=XLA flags added to XLA_FLAGS (repeatable)")
    p.add_argument("--tree", action="append", help="LABEL=DIR holding another chronodreamer_jax (repeatable)")
    p.add_argument("--wm", action="append",
                   help="LABEL=field:value,... WorldModelConfig fields to replace (repeatable), e.g. g2=decode_frame_groups:2")
    p.add_argument("--rollout", action="append",
                   help="LABEL=keyword:value,... make_rollout keywords (plan workload; repeatable), "
                        "e.g. args=weights_as_arguments:true")
    p.add_argument("--decode-cache", default=None, help="the world model's decode_cache (default: the config's)")
    p.add_argument("--train-batch", type=int, default=16)
    p.add_argument("--repeats", type=int, default=7, help="timed calls per variant; the median is reported")
    p.add_argument("--no-base-again", dest="base_again", action="store_false",
                   help="do not rerun the baseline after the variants")
    p.add_argument("--child-timeout-s", type=float, default=180.0)
    p.add_argument("--until-s", type=float, default=None,
                   help="start no variant after this many seconds (less --min-left-s); cut a running one there")
    p.add_argument("--min-left-s", type=float, default=45.0)
    p.add_argument("--compile-cache", default=None,
                   help="a directory for jax's persistent compilation cache, shared by the children: a "
                        "program compiled before (the baseline run again, or in an earlier sweep on this "
                        "machine) is loaded, not compiled (its compile_s is then the load), and runs the "
                        "same kernels, autotuning included")
    p.add_argument("--smoke", action="store_true", help="tiny shapes: a CPU check of the script")
    p.add_argument("--out", default=None)
    p.add_argument("--child", choices=WORKLOADS, default=None, help=argparse.SUPPRESS)
    p.add_argument("--child-out", default=None, help=argparse.SUPPRESS)
    p.add_argument("--child-npy", default=None, help=argparse.SUPPRESS)
    p.add_argument("--child-tree", default=None, help=argparse.SUPPRESS)
    p.add_argument("--child-wm", default=None, help=argparse.SUPPRESS)
    p.add_argument("--child-rollout", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        if args.child_tree:  # before anything imports chronodreamer_jax
            sys.path.insert(0, os.path.abspath(args.child_tree))
        row = run_workload(args.child, args.child_npy, decode_cache=args.decode_cache, train_batch=args.train_batch,
                           repeats=args.repeats, smoke=args.smoke,
                           wm_overrides=json.loads(args.child_wm) if args.child_wm else None,
                           rollout_kwargs=json.loads(args.child_rollout) if args.child_rollout else None)
        with open(args.child_out, "w") as f:
            json.dump(row, f)
        return row
    print(f"workload {args.workload}; environment XLA_FLAGS={shlex.quote(os.environ.get('XLA_FLAGS', ''))}", flush=True)
    return sweep(args)


if __name__ == "__main__":
    main()
