"""Evaluates a trained tokenizer: reconstruction quality, codebook usage, throughput.

    python -m experiments.eval_tokenizer --run runs/tokenizer_small [--step N]
        [--rgb frames.npy] [--splat splats.npy] [--num 64] [--seed 2000] [--out DIR]

Frames: held-out synthetic frames (``--seed`` differs from the training seed 0 and the
validation seed 1000 of the configs) unless ``--rgb`` / ``--splat`` give ``.npy`` files of uint8
frames ``(N, H, W, 3)``. For each kind ("rgb", "splat") it measures PSNR (mean of per-frame
values capped at 100 dB, and ``psnr_db_dataset`` from the MSE over all frames) and SSIM of
``decode(encode(x))``, codebook usage (fraction of the codes used, perplexity), and encode /
decode throughput (frames/s, after a warm-up batch). Writes ``eval.json`` and
``reconstructions.png`` (per kind: a row of originals above a row of reconstructions) into
``--out`` (default ``<run>/eval``) and returns the result dict.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import numpy as np
from PIL import Image

from chronodreamer_jax.tokenizer import decode, encode, synthetic
from chronodreamer_jax.tokenizer.checkpoint import load_tokenizer
from chronodreamer_jax.tokenizer.metrics import codebook_usage, psnr, ssim


def load_frames(args, size: int) -> dict:
    frames = {}
    for kind, path, render in (("rgb", args.rgb, synthetic.rgb_frames), ("splat", args.splat, synthetic.splat_frames)):
        if path:
            arr = np.load(path, mmap_mode="r")
            if arr.ndim != 4 or arr.shape[-1] != 3 or arr.dtype != np.uint8:
                raise ValueError(f"{path}: expected uint8 frames (N, H, W, 3), got {arr.dtype} {arr.shape}")
            frames[kind] = np.asarray(arr[: args.num])
        elif not (args.rgb or args.splat):
            frames[kind] = render(args.num, size, args.seed)
    return frames


def evaluate_kind(params, cfg, frames: np.ndarray, batch_size: int) -> tuple:
    """``(metrics dict, tokens (N, h, w), reconstructions (N, H, W, 3) float32)``."""
    # Warm-up (compile) on one batch, outside the timings.
    warm = frames[:batch_size]
    jax.block_until_ready(decode(params, cfg, encode(params, cfg, warm)))
    tokens, recons, t_enc, t_dec, n_timed = [], [], 0.0, 0.0, 0
    for i in range(0, len(frames), batch_size):
        x = frames[i:i + batch_size]
        t0 = time.perf_counter()
        tok = jax.block_until_ready(encode(params, cfg, x))
        t1 = time.perf_counter()
        rec = jax.block_until_ready(decode(params, cfg, tok))
        t2 = time.perf_counter()
        if len(x) == len(warm):  # a ragged last batch would include a compile
            t_enc, t_dec, n_timed = t_enc + t1 - t0, t_dec + t2 - t1, n_timed + len(x)
        tokens.append(np.asarray(tok))
        recons.append(np.asarray(rec))
    tokens, recons = np.concatenate(tokens), np.concatenate(recons)
    target = frames.astype(np.float32) / 255.0
    # Per-frame PSNR, capped at 100 dB (an empty splat frame can be reconstructed exactly: inf).
    p = np.minimum(np.asarray(psnr(recons, target)), 100.0)
    mse = np.mean(np.square(recons - target))
    s = np.concatenate([np.asarray(ssim(recons[i:i + 64], target[i:i + 64])) for i in range(0, len(frames), 64)])
    metrics = {
        "num_frames": int(len(frames)),
        "psnr_db": float(np.mean(p)), "psnr_db_std": float(np.std(p)), "psnr_db_min": float(np.min(p)),
        "psnr_db_dataset": float(10.0 * np.log10(1.0 / max(mse, 1e-10))),  # from the MSE over all frames
        "ssim": float(np.mean(s)),
        "codebook": codebook_usage(tokens, cfg.codebook_size),
        "encode_frames_per_s": n_timed / t_enc if t_enc > 0 else None,
        "decode_frames_per_s": n_timed / t_dec if t_dec > 0 else None,
    }
    return metrics, tokens, recons


def save_png(path: str, originals: dict, recons: dict, count: int) -> None:
    rows = []
    for kind in originals:
        n = min(count, len(originals[kind]))
        rows.append(np.concatenate(list(originals[kind][:n]), axis=1))
        rows.append(np.concatenate(list(np.round(recons[kind][:n] * 255).astype(np.uint8)), axis=1))
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows]
    Image.fromarray(np.concatenate(rows, axis=0)).save(path)


def main(args) -> dict:
    params, cfg, step = load_tokenizer(args.run, args.step)
    frames = load_frames(args, cfg.image_size)
    out = args.out or os.path.join(args.run, "eval")
    os.makedirs(out, exist_ok=True)
    result = {"run": args.run, "step": step, "config": cfg.to_dict(), "seed": args.seed,
              "source": {"rgb": args.rgb or "synthetic", "splat": args.splat or "synthetic"},
              "machine": {"backend": jax.default_backend(), "device": jax.devices()[0].device_kind,
                          "cpu_count": os.cpu_count(), "platform": platform.platform()},
              "batch_size": args.batch_size, "kinds": {}}
    all_tokens, recons = [], {}
    for kind, x in frames.items():
        metrics, tokens, recons[kind] = evaluate_kind(params, cfg, x, args.batch_size)
        result["kinds"][kind] = metrics
        all_tokens.append(tokens.ravel())
        print(f"{kind}: PSNR {metrics['psnr_db']:.2f} dB, SSIM {metrics['ssim']:.4f}, "
              f"codes used {metrics['codebook']['codes_used']} (perplexity {metrics['codebook']['perplexity']:.0f}), "
              f"encode {metrics['encode_frames_per_s']:.1f} fr/s, decode {metrics['decode_frames_per_s']:.1f} fr/s",
              flush=True)
    result["codebook_all"] = codebook_usage(np.concatenate(all_tokens), cfg.codebook_size)
    with open(os.path.join(out, "eval.json"), "w", encoding="utf-8") as f:
        json.dump(result, f, indent=2)
    save_png(os.path.join(out, "reconstructions.png"), frames, recons, args.png_count)
    print(f"wrote {os.path.join(out, 'eval.json')} and reconstructions.png", flush=True)
    return result


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", required=True, help="training run directory (config.json, checkpoints/)")
    parser.add_argument("--step", type=int, default=None, help="checkpoint step (default: latest)")
    parser.add_argument("--rgb", default=None, help=".npy of uint8 RGB frames (N, H, W, 3)")
    parser.add_argument("--splat", default=None, help=".npy of uint8 contact-splat frames (N, H, W, 3)")
    parser.add_argument("--num", type=int, default=64, help="frames per kind")
    parser.add_argument("--seed", type=int, default=2000, help="seed of the held-out synthetic frames")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--png-count", type=int, default=8, help="frames per kind in the PNG")
    parser.add_argument("--out", default=None, help="output directory (default <run>/eval)")
    return parser.parse_args(argv)


if __name__ == "__main__":
    main(parse_args())
