"""Pre-compute the DreamerBench token files: ``python -m experiments.make_tokens --data ROOT --tokenizer RUN``.

For every archive under ``--data``: encode the ego RGB frames and the contact splats with the
trained tokenizer of run folder ``--tokenizer`` (``experiments.train_tokenizer``) and add
``video.bin``, ``contact_splat.bin`` (uint32 token ids, ``(N, h, w)``, frames in order) and
``segment_ids.bin`` (``(N,)`` episode of each frame) to the archive atomically. The metadata
records the token grid, ``S``, the codebook size and the tokenizer's identity (run, step and a
hash of its parameters); archives already tokenized by the same tokenizer are skipped, so an
interrupted run resumes.
"""

from __future__ import annotations

import argparse
import hashlib
import os

import chronodreamer_jax  # noqa: F401  (CPU XLA flag before jax starts)
import jax
import numpy as np

from chronodreamer_jax import train_utils
from chronodreamer_jax import tokenizer as tok
from chronodreamer_jax.data import add_token_files, open_dataset
from chronodreamer_jax.tokenizer.checkpoint import load_tokenizer


def params_fingerprint(params) -> str:
    """A short hash of the parameter values: which tokenizer made a token file."""
    digest = hashlib.sha256()
    for path, leaf in sorted(jax.tree_util.tree_leaves_with_path(params), key=lambda kv: jax.tree_util.keystr(kv[0])):
        digest.update(jax.tree_util.keystr(path).encode())
        digest.update(np.ascontiguousarray(np.asarray(leaf)).tobytes())
    return digest.hexdigest()[:16]


def encode_frames(params, cfg, frames_NHW3: np.ndarray, batch_size: int, bar=None) -> np.ndarray:
    """``(N, H, W, 3)`` uint8 -> ``(N, h, w)`` uint32 token ids, in batches (the last one padded
    to the batch size so that one compiled shape serves every call)."""
    out = []
    for start in range(0, len(frames_NHW3), batch_size):
        chunk = np.asarray(frames_NHW3[start : start + batch_size])
        n = len(chunk)
        if n < batch_size:
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], batch_size - n, axis=0)])
        out.append(np.asarray(tok.encode(params, cfg, chunk))[:n].astype(np.uint32))
        if bar is not None:
            bar.update(n)
    return np.concatenate(out)


def tokenize_dataset(data_root: str, tokenizer_run: str, batch_size: int = 64, force: bool = False,
                     progress: bool | None = None) -> list[dict]:
    """Adds token files to every archive of ``data_root``; returns one summary per archive."""
    params, cfg, step = load_tokenizer(tokenizer_run)
    identity = {"run": os.path.basename(os.path.normpath(tokenizer_run)), "step": step,
                "params_sha256_16": params_fingerprint(params), "levels": list(cfg.levels)}
    dataset = open_dataset(data_root)
    archives = list(dataset.archives)
    todo = [a for a in archives if force or a.metadata.get("tokenizer") != identity
            or any(name not in a.metadata["tokens"] for name in ("video.bin", "contact_splat.bin", "segment_ids.bin"))]
    frames_total = 2 * sum(a.total_frames for a in todo)
    bar = train_utils.progress_bar(frames_total, desc="tokens (frames)", disable=progress is False)
    summaries = []
    for archive in archives:
        if archive not in todo:
            summaries.append({"archive": archive.path.name, "skipped": True})
            continue
        rgb = archive.frames("rgb_ego")
        splat = archive.frames("contact_splat")
        if rgb.shape[1] % 8 or rgb.shape[2] % 8:
            raise ValueError(f"{archive.path}: frames of {rgb.shape[1:3]} are not divisible by 8")
        video = encode_frames(params, cfg, rgb, batch_size, bar)
        contact = encode_frames(params, cfg, splat, batch_size, bar)
        segments = np.asarray(archive.segment_ids(), np.uint32)
        path = archive.path
        archive.close()
        h, w = video.shape[1:]
        add_token_files(path, {"video.bin": video, "contact_splat.bin": contact, "segment_ids.bin": segments},
                        {"token_grid": [h, w], "tokens_per_frame": h * w, "codebook_size": int(np.prod(cfg.levels)),
                         "tokenizer": identity})
        usage = len(np.unique(video)) / float(np.prod(cfg.levels))
        summaries.append({"archive": path.name, "frames": len(video), "grid": [h, w], "video_code_usage": usage})
    bar.close()
    dataset.close()
    return summaries


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", default="data/dreamerbench")
    parser.add_argument("--tokenizer", default="runs/tokenizer_small", help="tokenizer training run folder")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--force", action="store_true", help="re-tokenize archives already done")
    args = parser.parse_args(argv)
    summaries = tokenize_dataset(args.data, args.tokenizer, args.batch_size, args.force)
    done = [s for s in summaries if not s.get("skipped")]
    print(f"tokenized {len(done)} archive(s), skipped {len(summaries) - len(done)} already done, under {args.data}")
    return summaries


if __name__ == "__main__":
    main()
