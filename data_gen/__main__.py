"""``python -m data_gen --config demo --out data/dreamerbench [--set key=value ...] [--scenarios a,b]``

Generates the DreamerBench archives (``make data``): every archive missing from ``--out`` is
simulated and written atomically, complete ones are kept (a re-run resumes), then the validator's
summary is printed. Exit status 0 when the output validates, 1 otherwise, 2 on a usage error.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from typing import Sequence

from chronodreamer_jax.data.layout import DatasetError


def _terminate(signum, frame):
    raise SystemExit(128 + signum)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m data_gen", description=__doc__.split("\n\n")[1])
    parser.add_argument("--config", default="demo", help="config dict of data_gen/configs: demo or paper")
    parser.add_argument("--out", default="data/dreamerbench", help="dataset folder (created)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config entry, e.g. --set episodes_per_scenario=2 "
                             "--set sim.frames_per_episode=32 (repeatable)")
    parser.add_argument("--scenarios", default=None, help="comma-separated scenarios (default: all four)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    return parser


def main(argv: Sequence[str] | None = None, backend=None) -> int:
    args = build_parser().parse_args(argv)
    from data_gen import generate as gen
    from data_gen import validate

    backend = backend or gen.default_backend()
    try:
        config = gen.load_config(args.config, args.overrides, backend)
        gen.build_sim_config(config, backend)  # SimConfig's own checks, before any work
        scenarios = None
        if args.scenarios:
            scenarios = [s.strip() for s in args.scenarios.split(",") if s.strip()]
            unknown = [s for s in scenarios if s not in backend.SCENARIOS]
            if unknown:
                raise ValueError(f"unknown scenarios {unknown}; known: {', '.join(backend.SCENARIOS)}")
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.print_config:
        print(json.dumps(config, indent=1, sort_keys=True))
        return 0
    # A plain `kill` should clean up like Ctrl-C does (the partial archive's temporary file).
    previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        result = gen.generate(config, args.out, scenarios, backend, progress=not args.no_progress)
    except DatasetError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    finally:
        signal.signal(signal.SIGTERM, previous)
    if result["written"]:
        rate = result["frames"] / result["seconds"] if result["seconds"] > 0 else float("nan")
        print(f"wrote {len(result['written'])} archives ({result['frames']} frames in {result['seconds']:.1f} s, "
              f"{rate:.1f} frames/s), kept {len(result['skipped'])} complete ones, in {args.out}")
    else:
        print(f"nothing to do: all {len(result['skipped'])} archives are complete in {args.out}")
    if not config["validate"]:
        return 0
    report = validate.validate_dataset(args.out, jobs=os.cpu_count() or 1)
    print(validate.format_summary(report))
    return 0 if report.ok else 1


if __name__ == "__main__":
    sys.exit(main())
