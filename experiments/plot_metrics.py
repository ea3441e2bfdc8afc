"""Training curves of a run folder: ``metrics.jsonl`` as line charts in a PNG.

  python -m experiments.plot_metrics runs/train_demo                    # -> runs/train_demo/curves.png
  python -m experiments.plot_metrics runs/tokenizer_small --keys loss,psnr,eval_psnr_rgb --out tok.png

Without ``--keys`` the panels are ``train_utils.CURVE_PANELS``: the total loss, its terms, the
masked-token accuracies, PSNR, the gradient norm and the throughput, those the file has. Both
trainers (``experiments.train``, ``experiments.train_tokenizer``) write ``curves.png`` at the end
of a run; this redraws it, e.g. while a run is still going.
"""

from __future__ import annotations

import argparse

from chronodreamer_jax import train_utils


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", help="run folder holding metrics.jsonl")
    p.add_argument("--keys", default=None, help="comma list of metrics, one panel each (default: the standard panels)")
    p.add_argument("--out", default=None, help="PNG path (default RUN/curves.png)")
    p.add_argument("--title", default=None)
    return p.parse_args(argv)


def main(argv=None) -> str:
    args = parse_args(argv)
    keys = [k.strip() for k in args.keys.split(",") if k.strip()] if args.keys else None
    path = train_utils.write_training_curves(args.run, args.out, keys, args.title)
    print(f"wrote {path}", flush=True)
    return path


if __name__ == "__main__":
    main()
