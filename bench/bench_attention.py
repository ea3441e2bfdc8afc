"""Benchmark of the spatial attention kernels at the paper's shapes: cuDNN flash against Pallas/Triton.

The spatial attention (S + 1 = 1,025 tokens per frame, 8 heads of d = 32) is the largest single
kernel of the world model: in the eleventh session's H100 profile, cuDNN's flash forward took 42.6
of the cached ``generate``'s 200 ms (408 calls) and forward + backward 28% of the train step. With
d = 32 a flash kernel is bound by its exponentials and softmax bookkeeping, not by the matrix units,
so a kernel tiled for that head size may beat the library's. This times, in one run:

* ``cudnn``: ``jax.nn.dot_product_attention(implementation="cudnn")`` as the model calls it
  (unpadded forward; padded to 1,088 with masked keys where the backward is needed);
* ``xla``: ``implementation="xla"`` (materialised logits), as a reference point;
* ``pallas-BQxBK[-wW][-sS]``: ``jax.experimental.pallas.ops.gpu.attention.mha`` (Triton), the
  sequence padded to a multiple of the blocks with the padding in its own segment, block sizes
  ``BQ x BK``, ``W`` warps, ``S`` pipeline stages;
* ``mgpu-BQxBK[-sS]``: ``transformer.mgpu_dot_product_attention``, FlashAttention-3 in Mosaic GPU
  (Hopper only; float16, heads padded to 64 with a mask column, forward only), ``S`` pipelined
  key/value steps.

``--layers L`` times L layers' attention in one ``lax.scan`` (each its own q, k, v) and reports ms
per layer, as the model runs it: one call's dispatch (~0.1 ms) would swamp a 0.05 ms kernel.

Shapes (sequences N = batch x frames): ``gen1`` N = 8 (the planner's one-frame pass), ``gen2`` N = 16
(the two-frame pass), forward only; ``train`` N = 256 (batch 16 x 16 frames), forward + backward.
Every variant is checked against a float32 einsum on the first sequences (``max err``).

    python -m bench.bench_attention [--out runs/bench_attention.json] [--shapes gen1,gen2,train]
        [--variants cudnn,xla,pallas-64x64,pallas-128x64,mgpu-64x64] [--layers 24]

Prints a table and writes JSON (device, jax version, commit, every row).
"""

from __future__ import annotations

import argparse
import platform

import chronodreamer_jax  # noqa: F401  (sets the CPU XLA flag before jax starts)
import jax
import jax.numpy as jnp
import numpy as np

from bench.bench_splat import git_commit, pallas_variant, time_call, write_result
from chronodreamer_jax.model.transformer import (mgpu_dot_product_attention, padded_dot_product_attention,
                                                 pallas_dot_product_attention)

SHAPES = {"gen1": (8, False), "gen2": (16, False), "train": (256, True)}  # sequences, backward?
SEQ, HEADS, HEAD_DIM = 1025, 8, 32


def attention_fn(variant: str, backward: bool, interpret: bool = False):
    """``(q, k, v) -> out`` over ``(N, SEQ, H, d)`` bf16 for one variant."""
    scale = HEAD_DIM ** -0.5
    if variant == "cudnn":
        return lambda q, k, v: padded_dot_product_attention(q, k, v, scale=scale, is_causal=False,
                                                            implementation="cudnn", multiple=64 if backward else 0)
    if variant == "xla":
        return lambda q, k, v: jax.nn.dot_product_attention(q, k, v, scale=scale, implementation="xla")
    if variant.startswith("pallas-"):
        block_q, block_k, warps, stages = pallas_variant(variant)
        tuned = {"stages": stages} if stages is not None else {}  # else the function's own default
        return lambda q, k, v: pallas_dot_product_attention(q, k, v, scale=scale, blocks=(block_q, block_k),
                                                            warps=warps, interpret=interpret, **tuned)
    if variant.startswith("mgpu-"):
        if backward:
            raise ValueError("the mgpu attention is forward only")
        block_q, block_k, warps, stages = pallas_variant("pallas-" + variant[len("mgpu-"):])
        if warps is not None:
            raise ValueError(f"the mgpu attention takes no warp count: {variant!r}")
        tuned = {"steps": stages} if stages is not None else {}
        return lambda q, k, v: mgpu_dot_product_attention(q, k, v, scale=scale, blocks=(block_q, block_k), **tuned)
    raise ValueError(f"unknown variant {variant!r}; use cudnn, xla, pallas-BQxBK[-wW][-sS] or mgpu-BQxBK[-sS]")


def over_layers(fn, layers: int):
    """``(q, k, v)`` of shape (L, N, SEQ, H, d) -> the sum over the L layers' outputs, in one scan."""
    def body(total, qkv):
        return total + fn(*qkv).astype(jnp.float32), None

    return lambda q, k, v: jax.lax.scan(body, jnp.zeros(q.shape[1:], jnp.float32), (q, k, v))[0]


def reference(q, k, v):
    logits = jnp.einsum("nqhd,nkhd->nhqk", q.astype(jnp.float32), k.astype(jnp.float32)) * HEAD_DIM ** -0.5
    return jnp.einsum("nhqk,nkhd->nqhd", jax.nn.softmax(logits, -1), v.astype(jnp.float32))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="runs/bench_attention.json")
    parser.add_argument("--shapes", default="gen1,gen2,train")
    parser.add_argument("--variants", default="cudnn,pallas-64x64,pallas-128x64,pallas-64x32")
    parser.add_argument("--layers", type=int, default=1,
                        help="layers per timed call (a lax.scan); times are reported per layer")
    args = parser.parse_args(argv)
    if args.layers < 1:
        parser.error("--layers must be >= 1")
    device = jax.devices()[0]
    rows, failed = [], {}
    rng = np.random.default_rng(0)
    for shape in args.shapes.split(","):
        n, backward = SHAPES[shape]
        layers = 1 if backward else args.layers
        q, k, v = (jnp.asarray(rng.normal(size=(layers, n, SEQ, HEADS, HEAD_DIM)), jnp.bfloat16) for _ in range(3))
        expected = np.asarray(reference(q[0, :2], k[0, :2], v[0, :2]))
        for variant in args.variants.split(","):
            try:
                fn = attention_fn(variant, backward)
                err = float(np.max(np.abs(np.asarray(jax.jit(fn)(q[0, :2], k[0, :2], v[0, :2]), np.float32)
                                          - expected)))
                if backward:
                    grad = jax.jit(jax.grad(lambda q, k, v: jnp.sum(fn(q, k, v).astype(jnp.float32) ** 2),
                                            argnums=(0, 1, 2)))
                    seconds = time_call(grad, q[0], k[0], v[0])
                else:
                    seconds = time_call(jax.jit(over_layers(fn, layers)), q, k, v) / layers
            except Exception as exc:  # a kernel that does not compile here: report it, time the others
                print(f"  {shape} {variant} failed: {type(exc).__name__}: {str(exc)[-400:]}", flush=True)
                failed[f"{shape}:{variant}"] = f"{type(exc).__name__}: {str(exc)[-2000:]}"
                continue
            flops = 4 * n * HEADS * SEQ * SEQ * HEAD_DIM * (3.5 if backward else 1.0)
            rows.append(dict(shape=shape, sequences=n, backward=backward, variant=variant, layers=layers, seconds=seconds,
                             tflops=flops / seconds / 1e12, max_error=err))
            print(f"  {shape:>5} {variant:>22}: {seconds * 1e3:8.3f} ms  max err {err:.1e}", flush=True)
    result = dict(benchmark="attention", device=str(device.device_kind), platform=device.platform, jax=jax.__version__,
                  python=platform.python_version(), commit=git_commit(), seq=SEQ, heads=HEADS, head_dim=HEAD_DIM,
                  rows=rows, failed=failed)
    print(f"\nspatial attention ({SEQ} tokens, {HEADS} heads x {HEAD_DIM}) on {device.device_kind}, jax {jax.__version__}, "
          f"commit {result['commit']}")
    header = f"{'shape':>6} {'N':>5} {'pass':>8} {'variant':>22} {'ms/layer':>9} {'TFLOP/s':>8} {'max err':>9}"
    print(header)
    print("-" * len(header))
    for r in rows:
        print(f"{r['shape']:>6} {r['sequences']:>5} {'fwd+bwd' if r['backward'] else 'fwd':>8} {r['variant']:>22} "
              f"{r['seconds'] * 1e3:>9.3f} {r['tflops']:>8.1f} {r['max_error']:>9.1e}")
    write_result(args.out, result)
    return result


if __name__ == "__main__":
    main()
