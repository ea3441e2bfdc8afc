"""Benchmark of the cached temporal attention at the planner's shapes: XLA's "reduce" form against
the Pallas/Triton kernel.

In the planner's rollout (paper config, 8 candidates x 8 future frames x 2 MaskGIT steps) the
cached temporal attention took 28.3 of ~146 ms of kernels on an H100 (thirty-sixth session), while
the bytes it must read (the one shared prompt, 7 frames, and the rows' visible cache entries) take
~7 ms at the card's bandwidth. This times one call over all L layers (a ``lax.scan``, each layer
picking its slice of the stacked caches, as the model's layer scan does) for:

* ``reduce``: :func:`cached_temporal_attention` with ``impl="reduce"`` on the layer's slices;
* ``pallas-rR-wW[-tN]``: :func:`pallas_cached_temporal_attention` over the stacked caches, ``R``
  rows (positions) per program, ``W`` warps, runs of up to ``N`` consecutive times per load (1).

Shapes: the rows' cache holds the ``T_total - Tp`` = 9 future times, the prompt's ``Tp`` = 7
frames are apart with batch 1; ``pass`` is ``C``, the chunk frames (2: the 2-frame pass, 1: a
MaskGIT pass); ``visible`` is the static bound of the frame group (2, 4, 6, 8 for 4 groups of 2
frames) and ``t0`` its last frame's time. Every variant is checked against the einsum form on
layer 0 (``max err``); bytes counts what must be read once (prompt, visible cache, chunk) and
written, for the ``GB/s`` column.

    python -m bench.bench_cached_temporal [--out runs/bench_cached_temporal.json]
        [--variants reduce,pallas-r16-w4,pallas-r32-w4] [--visible 2,4,6,8] [--passes 2,1]

Prints a table and writes JSON (device, jax version, commit, every row).
"""

from __future__ import annotations

import argparse
import platform
import re

import chronodreamer_jax  # noqa: F401  (sets the CPU XLA flag before jax starts)
import jax
import jax.numpy as jnp
import numpy as np

from bench.bench_splat import git_commit, time_call, write_result
from chronodreamer_jax.model.transformer import cached_temporal_attention, pallas_cached_temporal_attention

# The paper planner: 24 layers, 8 candidate rows, S + 1 = 1,025 positions, 8 heads of 32; the
# prompt's 7 frames but the last are kept apart (batch 1) and the rows' cache holds 16 - 7 times.
PAPER = dict(layers=24, rows=8, positions=1025, heads=8, head_dim=32, prompt=7, cache=9)


def parse_variant(name: str):
    """``"reduce"`` -> None; ``"pallas-r16-w4"`` -> (16, 4, 1); ``"pallas-r16-w4-t8"`` -> (16, 4, 8)."""
    if name == "reduce":
        return None
    match = re.fullmatch(r"pallas-r(\d+)-w(\d+)(?:-t(\d+))?", name)
    if not match:
        raise ValueError(f"unknown variant {name!r}; use reduce or pallas-rR-wW[-tN] (e.g. pallas-r16-w4-t4)")
    return int(match.group(1)), int(match.group(2)), int(match.group(3) or 1)


def attention_over_layers(variant: str, scale: float, visible: int, interpret: bool = False):
    """``(q, k, v, kc, vc, kp, vp, t0) -> (L, B, C, P, H, d)``: every layer's attention for one
    chunk (the same queries at each layer), as the model's layer scan would call it."""
    tuned = parse_variant(variant)

    def one_layer(q, k, v, kc, vc, kp, vp, t0, layer):
        if tuned is None:
            return cached_temporal_attention(q, k, v, kc[layer], vc[layer], t0, scale=scale, impl="reduce",
                                             k_prompt_BPHTd=kp[layer], v_prompt_BPHTd=vp[layer], visible=visible)
        rows, warps, time_block = tuned
        return pallas_cached_temporal_attention(q, k, v, kc, vc, layer, t0, scale=scale, k_prompt_LBPHTd=kp,
                                                v_prompt_LBPHTd=vp, visible=visible, rows=rows, warps=warps,
                                                time_block=time_block, interpret=interpret)

    def run(q, k, v, kc, vc, kp, vp, t0):
        def body(_, layer):
            return None, one_layer(q, k, v, kc, vc, kp, vp, t0, layer)
        return jax.lax.scan(body, None, jnp.arange(kc.shape[0]))[1]

    return jax.jit(run)


def make_inputs(rng, shapes: dict, chunk: int, dtype=jnp.bfloat16):
    L, B, P, H, d = (shapes[n] for n in ("layers", "rows", "positions", "heads", "head_dim"))
    normal = lambda *s: jnp.asarray(rng.normal(size=s), dtype)  # noqa: E731
    q, k, v = (normal(B, chunk, P, H, d) for _ in range(3))
    kc, vc = normal(L, B, P, H, shapes["cache"], d), normal(L, B, P, H, shapes["cache"], d)
    kp, vp = normal(L, 1, P, H, shapes["prompt"], d), normal(L, 1, P, H, shapes["prompt"], d)
    return q, k, v, kc, vc, kp, vp


def bytes_moved(shapes: dict, chunk: int, visible: int, itemsize: int = 2) -> int:
    """Bytes a call over all layers must move at least: the prompt and the visible cache entries
    (keys and values) read once, the chunk's q/k/v read and its output written."""
    L, B, P, H, d = (shapes[n] for n in ("layers", "rows", "positions", "heads", "head_dim"))
    per_time = P * H * d * itemsize * 2  # keys and values of one time
    return L * (shapes["prompt"] * per_time + B * visible * per_time + 4 * B * chunk * P * H * d * itemsize)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="runs/bench_cached_temporal.json")
    parser.add_argument("--variants", default="reduce,pallas-r16-w4,pallas-r32-w4,pallas-r16-w2,pallas-r64-w4")
    parser.add_argument("--visible", default="2,4,6,8", help="visible cache entries (the frame groups' bounds)")
    parser.add_argument("--passes", default="2,1", help="chunk frames per pass: 2 (commit + step 0), 1 (a step)")
    parser.add_argument("--tiny", action="store_true", help="small shapes (the CPU: Pallas' interpreter)")
    args = parser.parse_args(argv)
    device = jax.devices()[0]
    shapes = dict(PAPER)
    if args.tiny:
        shapes.update(layers=2, rows=2, positions=33, heads=2, head_dim=8)
    interpret = device.platform == "cpu"
    scale = shapes["head_dim"] ** -0.5
    variants = args.variants.split(",")
    for name in variants:
        parse_variant(name)  # a typo fails before anything is timed
    rng = np.random.default_rng(0)
    rows, failed = [], {}
    for chunk in (int(c) for c in args.passes.split(",")):
        inputs = make_inputs(rng, shapes, chunk)
        for visible in (int(n) for n in args.visible.split(",")):
            if not 1 <= visible <= shapes["cache"]:
                raise SystemExit(f"--visible {visible}: must be in [1, {shapes['cache']}]")
            # t0: the group's last frame, which sees every visible entry (its first sees one fewer).
            t0 = jnp.int32(shapes["prompt"] + visible)
            q, k, v, kc, vc, kp, vp = inputs
            expected = np.asarray(cached_temporal_attention(
                q.astype(jnp.float32), k.astype(jnp.float32), v.astype(jnp.float32), kc[0].astype(jnp.float32),
                vc[0].astype(jnp.float32), t0, scale=scale, impl="einsum", k_prompt_BPHTd=kp[0].astype(jnp.float32),
                v_prompt_BPHTd=vp[0].astype(jnp.float32)))
            for variant in variants:
                try:
                    fn = attention_over_layers(variant, scale, visible, interpret=interpret)
                    out = fn(*inputs, t0)
                    err = float(np.max(np.abs(np.asarray(out[0], np.float32) - expected)))
                    seconds = time_call(fn, *inputs, t0)
                except Exception as exc:  # a kernel that does not compile here: report it, time the others
                    print(f"  C={chunk} visible={visible} {variant} failed: {type(exc).__name__}: {str(exc)[-400:]}",
                          flush=True)
                    failed[f"{chunk}:{visible}:{variant}"] = f"{type(exc).__name__}: {str(exc)[-2000:]}"
                    continue
                nbytes = bytes_moved(shapes, chunk, visible)
                rows.append(dict(chunk=chunk, visible=visible, variant=variant, seconds=seconds,
                                 us_per_layer=seconds / shapes["layers"] * 1e6, gbytes_per_s=nbytes / seconds / 1e9,
                                 max_error=err))
                print(f"  C={chunk} visible={visible} {variant:>16}: {seconds * 1e3:8.3f} ms  max err {err:.1e}",
                      flush=True)
    result = dict(benchmark="cached_temporal", device=str(device.device_kind), platform=device.platform,
                  jax=jax.__version__, python=platform.python_version(), commit=git_commit(), shapes=shapes,
                  rows=rows, failed=failed)
    print(f"\ncached temporal attention over {shapes['layers']} layers ({shapes['rows']} rows x {shapes['positions']} "
          f"positions x {shapes['heads']} heads x {shapes['head_dim']}; prompt {shapes['prompt']} apart, cache "
          f"{shapes['cache']}) on {device.device_kind}, jax {jax.__version__}, commit {result['commit']}")
    header = f"{'C':>2} {'visible':>7} {'variant':>16} {'ms':>8} {'us/layer':>9} {'GB/s':>7} {'vs reduce':>9} {'max err':>8}"
    print(header)
    print("-" * len(header))
    base = {(r["chunk"], r["visible"]): r["seconds"] for r in rows if r["variant"] == "reduce"}
    for r in rows:
        ratio = base.get((r["chunk"], r["visible"]))
        vs = f"{ratio / r['seconds']:.2f}x" if ratio else "-"
        print(f"{r['chunk']:>2} {r['visible']:>7} {r['variant']:>16} {r['seconds'] * 1e3:>8.3f} "
              f"{r['us_per_layer']:>9.1f} {r['gbytes_per_s']:>7.0f} {vs:>9} {r['max_error']:>8.1e}")
    write_result(args.out, result)
    return result


if __name__ == "__main__":
    main()
