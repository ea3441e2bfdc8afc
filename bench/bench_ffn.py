"""Benchmark of the blocks' FFN half in decoding: XLA's fusions against the fused Pallas/Triton kernel.

``x + W_out^T gelu(W_in^T LayerNorm(x) + b_in) + b_out`` at the paper config's sizes (d_model 256,
d_ff 1024, bf16), over the rows of the planner's passes: ``gen1`` 8 candidates x 1 frame x 1,025
positions (MaskGIT's later steps), ``gen2`` the 2-frame pass (the finished frame and the next one's
first step). Each variant runs over a ``lax.scan`` of the 24 layers' weights, as the model's layer
scan does (one call times 24 kernels, not Python's dispatch), and is reported per layer.

* ``xla``: the model's own form (``lean_layer_norm``, two ``nn.Dense``-style bf16 matmuls with their
  biases in bf16, ``lean_gelu``): what ``ffn_impl="xla"`` runs;
* ``pallas-RxF[-wW]``: ``transformer.pallas_fused_ffn`` with ``R`` rows per program, ``F`` hidden
  units per inner step and ``W`` warps (``ffn_impl="pallas"`` runs the module's defaults).

Every variant is checked against a float32 evaluation of the same function (``max err``).

``--part norm_qkv`` times the spatial half's input side instead, LayerNorm -> QKV projection ->
QK-norms (8 heads of 32): ``xla`` is the model's form (``spatial_qkv_impl="xla"``),
``pallas-R[-wW][-hN]`` ``transformer.pallas_norm_qkv`` with ``R`` rows and ``N`` heads (default all)
per program (``spatial_qkv_impl="pallas"``).

    python -m bench.bench_ffn [--out runs/bench_ffn.json] [--shapes gen1,gen2]
        [--variants xla,pallas-64x128,pallas-64x64-w8] [--part ffn|norm_qkv]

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
from chronodreamer_jax.model.transformer import (PALLAS_FFN_BLOCKS, PALLAS_FFN_WARPS, PALLAS_QKV_WARPS, lean_gelu,
                                                 lean_layer_norm, pallas_fused_ffn, pallas_norm_qkv)

SHAPES = {"gen1": 8 * 1025, "gen2": 16 * 1025}  # rows per pass
D_MODEL, D_FF, LAYERS, HEADS = 256, 1024, 24, 8
HEAD_DIM = D_MODEL // HEADS


def pallas_variant(name: str) -> tuple:
    """``"pallas-64x128-w8"`` -> ``((64, 128), 8)``; the warps default to the module's."""
    m = re.fullmatch(r"pallas-(\d+)x(\d+)(?:-w(\d+))?", name)
    if not m:
        raise ValueError(f"unknown variant {name!r}; use xla or pallas-RxF[-wW]")
    return (int(m[1]), int(m[2])), int(m[3]) if m[3] else PALLAS_FFN_WARPS


def qkv_variant(name: str) -> tuple:
    """``"pallas-64-w8-h1"`` -> ``(64, 8, 1)``: rows, warps (default the module's), heads per
    program (default None: all)."""
    m = re.fullmatch(r"pallas-(\d+)(?:-w(\d+))?(?:-h(\d+))?", name)
    if not m:
        raise ValueError(f"unknown variant {name!r}; use xla or pallas-R[-wW][-hN]")
    return int(m[1]), int(m[2]) if m[2] else PALLAS_QKV_WARPS, int(m[3]) if m[3] else None


def xla_norm_qkv(x, g, b, w, wb, qg, qb, kg, kb):
    """The model's "xla" form (``STBlock._spatial``'s input side, weights in bf16): (M, D) -> (3, M, D)."""
    h = lean_layer_norm(x, g, b)
    q, k, v = (jnp.dot(h, w[:, i * D_MODEL:(i + 1) * D_MODEL]) + wb[i * D_MODEL:(i + 1) * D_MODEL] for i in range(3))
    heads = lambda a: a.reshape(a.shape[0], HEADS, HEAD_DIM)  # noqa: E731
    q, k = lean_layer_norm(heads(q), qg, qb), lean_layer_norm(heads(k), kg, kb)
    return jnp.stack([q.reshape(x.shape), k.reshape(x.shape), v])


def pallas_norm_qkv_rows(rows: int, warps: int, heads: int | None, interpret: bool):
    def run(x, g, b, w, wb, qg, qb, kg, kb):
        out = pallas_norm_qkv(x, g, b, w, wb, (qg, qb, kg, kb), num_heads=HEADS, rows=rows, warps=warps,
                              heads_per_program=heads, interpret=interpret)
        return jnp.stack([a.reshape(x.shape) for a in out])
    return run


def reference_norm_qkv(x, g, b, w, wb, qg, qb, kg, kb):
    f = lambda a: a.astype(jnp.float32)  # noqa: E731
    ln = lambda a, s, t: (a - a.mean(-1, keepdims=True)) * jax.lax.rsqrt(a.var(-1, keepdims=True) + 1e-6) * s + t  # noqa: E731
    y = ln(f(x), f(g), f(b)) @ f(w) + f(wb)
    heads = lambda a: a.reshape(a.shape[0], HEADS, HEAD_DIM)  # noqa: E731
    q, k, v = (y[:, i * D_MODEL:(i + 1) * D_MODEL] for i in range(3))
    return jnp.stack([ln(heads(q), f(qg), f(qb)).reshape(x.shape), ln(heads(k), f(kg), f(kb)).reshape(x.shape), v])


def random_qkv_weights(rng, layers: int):
    bf = jnp.bfloat16
    n = lambda *shape, s=1.0: rng.normal(size=(layers,) + shape).astype(np.float32) * s  # noqa: E731
    return (jnp.asarray(1 + 0.1 * n(D_MODEL)), jnp.asarray(0.1 * n(D_MODEL)),
            jnp.asarray(n(D_MODEL, 3 * D_MODEL, s=D_MODEL ** -0.5), bf), jnp.asarray(n(3 * D_MODEL, s=0.1), bf),
            jnp.asarray(1 + 0.1 * n(HEAD_DIM)), jnp.asarray(0.1 * n(HEAD_DIM)),
            jnp.asarray(1 + 0.1 * n(HEAD_DIM)), jnp.asarray(0.1 * n(HEAD_DIM)))


def xla_ffn(x, g, b, w_in, b_in, w_out, b_out):
    """The model's "xla" form (``STBlock._ffn`` with lean activations, weights cast to bf16 once)."""
    h = lean_gelu(jnp.dot(lean_layer_norm(x, g, b), w_in) + b_in)
    return x + (jnp.dot(h, w_out) + b_out)


def reference(x, g, b, w_in, b_in, w_out, b_out):
    f = lambda a: a.astype(jnp.float32)  # noqa: E731
    xf = f(x)
    mean = xf.mean(-1, keepdims=True)
    xn = (xf - mean) * jax.lax.rsqrt(((xf - mean) ** 2).mean(-1, keepdims=True) + 1e-6) * f(g) + f(b)
    return xf + jax.nn.gelu(xn @ f(w_in) + f(b_in), approximate=False) @ f(w_out) + f(b_out)


def layer_scan(ffn, chain=lambda y: y):
    """``(x, stacked weights) -> x`` through every layer's FFN in a ``lax.scan``; ``chain``: the next
    layer's input from a layer's output (one of norm_qkv's three)."""
    def run(x, weights):
        return jax.lax.scan(lambda x, w: (chain(ffn(x, *w)), None), x, weights)[0]
    return jax.jit(run)


def random_weights(rng, layers: int):
    bf = jnp.bfloat16
    n = lambda *shape, s=1.0: rng.normal(size=(layers,) + shape).astype(np.float32) * s  # noqa: E731
    return (jnp.asarray(1 + 0.1 * n(D_MODEL)), jnp.asarray(0.1 * n(D_MODEL)),
            jnp.asarray(n(D_MODEL, D_FF, s=D_MODEL ** -0.5), bf), jnp.asarray(n(D_FF, s=0.1), bf),
            jnp.asarray(n(D_FF, D_MODEL, s=D_FF ** -0.5 / 4), bf), jnp.asarray(n(D_MODEL, s=0.1), bf))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="runs/bench_ffn.json")
    parser.add_argument("--shapes", default="gen1,gen2")
    parser.add_argument("--variants", default="xla,pallas-64x128,pallas-64x64,pallas-32x128,pallas-64x128-w8,"
                                              "pallas-128x64-w8,pallas-32x256-w8")
    parser.add_argument("--layers", type=int, default=LAYERS)
    parser.add_argument("--rows", type=int, default=None, help="override the shapes' rows (a CPU check)")
    parser.add_argument("--part", choices=("ffn", "norm_qkv"), default="ffn")
    args = parser.parse_args(argv)
    if args.part == "norm_qkv" and args.variants == parser.get_default("variants"):
        args.variants = "xla,pallas-64,pallas-64-h1,pallas-64-h2,pallas-128-w8-h1,pallas-64-w8-h1"
    qkv = args.part == "norm_qkv"
    device = jax.devices()[0]
    interpret = device.platform == "cpu"
    rng = np.random.default_rng(0)
    weights = (random_qkv_weights if qkv else random_weights)(rng, args.layers)
    rows, failed = [], {}
    for shape in args.shapes.split(","):
        m = args.rows or SHAPES[shape]
        x = jnp.asarray(rng.normal(size=(m, D_MODEL)), jnp.bfloat16)
        one = jax.tree_util.tree_map(lambda a: a[0], weights)
        expected = np.asarray((reference_norm_qkv if qkv else reference)(x[:256], *one))
        for variant in args.variants.split(","):
            try:
                if variant == "xla":
                    ffn = xla_norm_qkv if qkv else xla_ffn
                elif qkv:
                    ffn = pallas_norm_qkv_rows(*qkv_variant(variant), interpret)
                else:
                    blocks, warps = pallas_variant(variant)
                    ffn = lambda x, *w, blocks=blocks, warps=warps: pallas_fused_ffn(  # noqa: E731
                        x, *w, blocks=blocks, warps=warps, interpret=interpret)
                err = float(np.max(np.abs(np.asarray(jax.jit(ffn)(x[:256], *one), np.float32) - expected)))
                # norm_qkv: the next layer's input depends on q, k and v (none can be dropped as
                # unused); its one elementwise fusion is the same for both forms.
                chain = (lambda y: y[2] + y[0] * y[1]) if qkv else (lambda y: y)
                seconds = time_call(layer_scan(ffn, chain), x, weights)
            except Exception as exc:  # noqa: BLE001 - a block size Triton cannot compile: report, time the others
                print(f"  {shape} {variant} failed: {type(exc).__name__}: {str(exc)[-400:]}", flush=True)
                failed[f"{shape}:{variant}"] = f"{type(exc).__name__}: {str(exc)[-2000:]}"
                continue
            per_layer = seconds / args.layers
            flops = 2 * m * D_MODEL * 3 * D_MODEL if qkv else 4 * m * D_MODEL * D_FF
            rows.append(dict(shape=shape, rows=m, variant=variant, us_per_layer=per_layer * 1e6,
                             tflops=flops / per_layer / 1e12, max_error=err))
            print(f"  {shape:>5} {variant:>18}: {per_layer * 1e6:9.2f} us per layer  max err {err:.1e}", flush=True)
    result = dict(benchmark=args.part, device=str(device.device_kind), platform=device.platform, jax=jax.__version__,
                  python=platform.python_version(), commit=git_commit(), d_model=D_MODEL, d_ff=D_FF,
                  layers=args.layers, rows=rows, failed=failed)
    what = (f"LayerNorm -> QKV -> QK-norms ({HEADS} heads of {HEAD_DIM})" if qkv
            else f"FFN half of a block (d_model {D_MODEL}, d_ff {D_FF}, bf16)")
    print(f"\n{what} on {device.device_kind}, jax {jax.__version__}, commit {result['commit']}")
    header = f"{'shape':>6} {'rows':>6} {'variant':>18} {'us/layer':>9} {'TFLOP/s':>8} {'vs xla':>7} {'max err':>9}"
    print(header)
    print("-" * len(header))
    base = {r["shape"]: r["us_per_layer"] for r in rows if r["variant"] == "xla"}
    for r in rows:
        vs = f"{base[r['shape']] / r['us_per_layer']:.2f}x" if r["shape"] in base else "-"
        print(f"{r['shape']:>6} {r['rows']:>6} {r['variant']:>18} {r['us_per_layer']:>9.2f} {r['tflops']:>8.1f} "
              f"{vs:>7} {r['max_error']:>9.1e}")
    write_result(args.out, result)
    return result


if __name__ == "__main__":
    main()
