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

``--dataset ROOT`` instead evaluates on the held-out archives of a DreamerBench dataset (every
``--holdout-every``-th archive of a scenario, the trainers' split): the numbers above for each
scenario and kind under ``result["scenarios"]`` (printed as a table), and the contact numbers
under ``result["contact"]`` (see ``dataset_contact_eval``): PSNR on non-empty splat frames next
to an all-black frame, and the per-frame contact-event F1 (mean red channel of a splat above a
threshold vs the simulator's ``collision`` flag) of decoded held-out splats, with the threshold
fitted on decoded training-archive splats, next to the same F1 of the true splats (the ceiling).
``--splat-run`` evaluates the splats with a second tokenizer (the two-tokenizer variant).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import numpy as np

from chronodreamer_jax import evaluation, viz
from chronodreamer_jax.viz import to_float01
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


def reconstruct_frames(params, cfg, frames: np.ndarray, batch_size: int = 64) -> np.ndarray:
    """``decode(encode(frames))`` in batches, float32 in [0, 1]."""
    out = [np.asarray(decode(params, cfg, encode(params, cfg, frames[i:i + batch_size])))
           for i in range(0, len(frames), batch_size)]
    return np.concatenate(out) if out else np.zeros(frames.shape, np.float32)


def dataset_frames(root: str, holdout_every: int) -> dict:
    """``{"train"|"held": {"rgb", "splat", "collision", "scenario"}}`` of a DreamerBench dataset
    (uint8 frames, bool ``collision`` and the scenario name per frame), split with
    ``split_archives`` as the trainers do."""
    from chronodreamer_jax.data import open_dataset
    from chronodreamer_jax.data.windows import split_archives

    dataset = open_dataset(root)
    out = {}
    for split, archives in zip(("train", "held"), split_archives(dataset, holdout_every)):
        if not archives:
            raise ValueError(f"{root}: no {split} archives (holdout_every={holdout_every})")
        collision = [np.asarray(a.frames("collision")).astype(bool).ravel() for a in archives]
        out[split] = {"rgb": np.concatenate([a.frames("rgb_ego") for a in archives]),
                      "splat": np.concatenate([a.frames("contact_splat") for a in archives]),
                      "collision": np.concatenate(collision),
                      "scenario": np.concatenate([np.repeat(a.scenario, len(c)) for a, c in zip(archives, collision)])}
    dataset.close()
    return out


def contact_scores(decoded_splats, true_splats, collision_train, decoded_held, true_held, collision_held) -> dict:
    """Contact-event F1 on held-out frames of decoded and of true splats; each threshold on the
    mean red channel (``evaluation.contact_event_scores``) is fitted on the training frames of
    the same kind (decoded or true), with ``evaluation.best_threshold``."""
    out = {}
    for name, train, held in (("decoded", decoded_splats, decoded_held), ("true", true_splats, true_held)):
        s_train, s_held = evaluation.contact_event_scores(train), evaluation.contact_event_scores(held)
        t = evaluation.best_threshold(s_train, collision_train)
        out[name] = {"threshold": t, "train_f1": evaluation.precision_recall_f1(s_train > t, collision_train)["f1"],
                     **evaluation.precision_recall_f1(s_held > t, collision_held),
                     "auroc": evaluation.auroc(s_held, collision_held)}
    return out


def per_scenario_metrics(params, cfg, held: dict, batch_size: int = 32, splat_params=None, splat_cfg=None):
    """``evaluate_kind``'s numbers (PSNR, SSIM, codebook usage, throughput) of the held-out RGB and
    splat frames of each scenario, plus the splat PSNR over non-empty frames only; and the
    reconstructions ``{"rgb", "splat"}`` in the order of ``held``. ``held`` is
    ``dataset_frames(...)["held"]``."""
    sp, sc = (params, cfg) if splat_params is None else (splat_params, splat_cfg)
    out, recons = {}, {k: np.zeros(held[k].shape, np.float32) for k in ("rgb", "splat")}
    for scenario in dict.fromkeys(held["scenario"]):  # first-seen order
        mask = held["scenario"] == scenario
        out[scenario] = {}
        for kind, (p, c) in (("rgb", (params, cfg)), ("splat", (sp, sc))):
            metrics, _, rec = evaluate_kind(p, c, held[kind][mask], batch_size)
            recons[kind][mask] = rec
            out[scenario][kind] = metrics
        nonempty = held["splat"][mask].reshape(int(mask.sum()), -1).max(axis=1) > 0
        p_splat = np.minimum(np.asarray(psnr(recons["splat"][mask], to_float01(held["splat"][mask]))), 100.0)
        out[scenario]["splat"]["nonempty_frames"] = int(nonempty.sum())
        out[scenario]["splat"]["nonempty_psnr_db"] = float(np.mean(p_splat[nonempty])) if nonempty.any() else None
    return out, recons


def dataset_contact_eval(params, cfg, data: dict, splat_params=None, splat_cfg=None, held_recons=None) -> dict:
    """The held-out RGB / splat reconstruction and contact numbers of one (or, with
    ``splat_params``, a second splat) tokenizer; ``data`` is ``dataset_frames(...)``;
    ``held_recons`` (``{"rgb", "splat"}``, e.g. from ``per_scenario_metrics``) saves decoding the
    held-out frames again."""
    sp, sc = (params, cfg) if splat_params is None else (splat_params, splat_cfg)
    held, train = data["held"], data["train"]
    if held_recons is None:
        held_recons = {"rgb": reconstruct_frames(params, cfg, held["rgb"]),
                       "splat": reconstruct_frames(sp, sc, held["splat"])}
    rgb, splat = held_recons["rgb"], held_recons["splat"]
    splat_train = reconstruct_frames(sp, sc, train["splat"])
    rgb_t, splat_t = to_float01(held["rgb"]), to_float01(held["splat"])
    nonempty = held["splat"].reshape(len(held["splat"]), -1).max(axis=1) > 0
    p_splat = np.minimum(np.asarray(psnr(splat, splat_t)), 100.0)
    p_black = np.minimum(np.asarray(psnr(np.zeros_like(splat_t), splat_t)), 100.0)
    lit = held["splat"].max(axis=-1) > 0
    result = {
        "frames": {"held": int(len(held["rgb"])), "train": int(len(train["rgb"])), "nonempty_splat": int(nonempty.sum())},
        "rgb_psnr_db": float(np.mean(np.minimum(np.asarray(psnr(rgb, rgb_t)), 100.0))),
        "splat_psnr_db": float(np.mean(p_splat)),
        "nonempty_splat_psnr_db": float(np.mean(p_splat[nonempty])),
        "nonempty_black_psnr_db": float(np.mean(p_black[nonempty])),
        # Mean absolute red error on lit pixels of the targets: how well the force magnitude survives.
        "lit_red_mae": float(np.mean(np.abs(splat[..., 0] - splat_t[..., 0])[lit])) if lit.any() else None,
        "contact_f1": contact_scores(splat_train, train["splat"], train["collision"], splat, held["splat"],
                                     held["collision"]),
    }
    return result, {"rgb": rgb, "splat": splat}


def scenario_table(scenarios: dict) -> str:
    """A Markdown table of ``per_scenario_metrics``'s result."""
    lines = ["| scenario | frames | RGB PSNR dB | RGB SSIM | splat PSNR dB (non-empty frames) | splat SSIM | "
             "codes used (RGB) | perplexity (RGB) |", "|---|---|---|---|---|---|---|---|"]
    for name, m in scenarios.items():
        r, sp = m["rgb"], m["splat"]
        nonempty = "n/a" if sp["nonempty_psnr_db"] is None else f"{sp['nonempty_psnr_db']:.2f} ({sp['nonempty_frames']})"
        lines.append(f"| {name} | {r['num_frames']} | {r['psnr_db']:.2f} | {r['ssim']:.3f} | {nonempty} | "
                     f"{sp['ssim']:.3f} | {r['codebook']['codes_used']} | {r['codebook']['perplexity']:.0f} |")
    return "\n".join(lines)


def save_png(path: str, originals: dict, recons: dict, count: int, title: str = "") -> None:
    """Originals over their reconstructions, ``count`` frames of each kind (``viz.reconstruction_grid``)."""
    viz.save_png(path, viz.reconstruction_grid(originals, recons, count, title=title))


def main_dataset(args) -> dict:
    params, cfg, step = load_tokenizer(args.run, args.step)
    splat_params = splat_cfg = splat_step = None
    if args.splat_run:
        splat_params, splat_cfg, splat_step = load_tokenizer(args.splat_run)
    out = args.out or os.path.join(args.run, "eval")
    os.makedirs(out, exist_ok=True)
    data = dataset_frames(args.dataset, args.holdout_every)
    scenarios, held_recons = per_scenario_metrics(params, cfg, data["held"], args.batch_size, splat_params, splat_cfg)
    contact, recons = dataset_contact_eval(params, cfg, data, splat_params, splat_cfg, held_recons)
    result = {"run": args.run, "step": step, "splat_run": args.splat_run, "splat_step": splat_step,
              "dataset": args.dataset, "holdout_every": args.holdout_every, "device": jax.devices()[0].device_kind,
              "scenarios": scenarios, "contact": contact}
    print(scenario_table(scenarios), flush=True)
    f1 = contact["contact_f1"]
    print(f"held-out: RGB PSNR {contact['rgb_psnr_db']:.2f} dB; non-empty splat PSNR "
          f"{contact['nonempty_splat_psnr_db']:.2f} dB (all-black {contact['nonempty_black_psnr_db']:.2f} dB, "
          f"{contact['frames']['nonempty_splat']} frames); contact F1 decoded {f1['decoded']['f1']:.3f} "
          f"(AUROC {f1['decoded']['auroc']:.3f}) vs true splats {f1['true']['f1']:.3f} "
          f"(AUROC {f1['true']['auroc']:.3f})", flush=True)
    with open(os.path.join(out, "eval_dataset.json"), "w", encoding="utf-8") as f:
        json.dump(result, f, indent=2)
    order = viz.lit_frames_first(data["held"]["splat"])[: args.png_count]
    save_png(os.path.join(out, "reconstructions_dataset.png"),
             {k: data["held"][k][order] for k in ("rgb", "splat")}, {k: v[order] for k, v in recons.items()},
             args.png_count, title=f"held-out frames, step {step}")
    print(f"wrote {os.path.join(out, 'eval_dataset.json')} and reconstructions_dataset.png", flush=True)
    return result


def main(args) -> dict:
    if getattr(args, "dataset", None):
        return main_dataset(args)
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
    save_png(os.path.join(out, "reconstructions.png"), frames, recons, args.png_count, title=f"step {step}")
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
    parser.add_argument("--dataset", default=None, help="DreamerBench dataset root: evaluate on its held-out "
                        "archives, with contact-event F1 (writes eval_dataset.json)")
    parser.add_argument("--holdout-every", type=int, default=4, help="with --dataset: every n-th archive of a "
                        "scenario is held out (the trainers' split)")
    parser.add_argument("--splat-run", default=None, help="with --dataset: a second tokenizer run for the splats")
    return parser.parse_args(argv)


if __name__ == "__main__":
    main(parse_args())
