"""``python -m data_gen.validate <root>``: check every archive against its metadata; summarize.

Checks, per archive: the zip opens and its CRCs hold (``--no-crc`` skips reading every byte
twice); ``metadata.json`` is complete and agrees with the file name; every episode field is
present with the metadata's shape and dtype and the member size they imply; frame counts and
segmentation agree; token files have the size their metadata shape implies and
``segment_ids.bin`` equals the segmentation; all float fields are finite; contact modes are in
0..3 and 0 exactly where a slot is not valid. Per scenario: all archives the metadata announces
are present. Prints a table per scenario (archives, episodes, frames, collision-frame fraction,
valid contacts per frame, mean and 95th percentile of valid contact-force magnitudes, diverged
re-draws), a note for a collision fraction outside the 20-70% target, and exits 1 on any problem,
0 otherwise.

Archives are checked in parallel worker processes (``--jobs``, default: one per core): a paper
dataset holds gigabytes of deflated images, and one process inflating them took longer than a
device call had left. Interrupted (Ctrl-C, SIGTERM from a time limit), it still prints the table
of the archives it finished, marked as partial, and exits 2.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import math
import multiprocessing
import os
import signal
import sys
import zipfile
from pathlib import Path
from typing import Sequence

import numpy as np

from chronodreamer_jax.data import layout
from chronodreamer_jax.data.layout import DatasetError
from chronodreamer_jax.data.reader import Archive


@dataclasses.dataclass
class ScenarioStats:
    scenario: str
    archives: int = 0
    episodes: int = 0
    frames: int = 0
    collision_frames: int = 0
    valid_contacts: int = 0
    redraws: int = 0
    expected_archives: int | None = None
    indices: list = dataclasses.field(default_factory=list)
    magnitudes: list = dataclasses.field(default_factory=list)

    @property
    def collision_fraction(self) -> float:
        return self.collision_frames / self.frames if self.frames else math.nan

    @property
    def contacts_per_frame(self) -> float:
        return self.valid_contacts / self.frames if self.frames else math.nan

    def force_stats(self) -> tuple[float, float]:
        if not self.magnitudes:
            return math.nan, math.nan
        mags = np.concatenate(self.magnitudes)
        if not mags.size:
            return math.nan, math.nan
        return float(mags.mean()), float(np.percentile(mags, 95))

    def merge(self, other: "ScenarioStats") -> None:
        """Adds ``other`` (the same scenario, other archives) into this one."""
        for attr in ("archives", "episodes", "frames", "collision_frames", "valid_contacts", "redraws"):
            setattr(self, attr, getattr(self, attr) + getattr(other, attr))
        if other.expected_archives is not None:
            self.expected_archives = max(self.expected_archives or 0, other.expected_archives)
        self.indices += other.indices
        self.magnitudes += other.magnitudes


# The target for arm-object contact: 20-70% of recorded frames in every scenario.
COLLISION_TARGET = (0.2, 0.7)


@dataclasses.dataclass
class Report:
    root: Path
    stats: dict
    problems: list
    checked: int | None = None  # archives checked, when interrupted before all of them
    total: int | None = None

    @property
    def warnings(self) -> list:
        """Scenarios whose collision-frame fraction is outside COLLISION_TARGET (not errors)."""
        lo, hi = COLLISION_TARGET
        return [f"{s.scenario}: collision in {s.collision_fraction:.1%} of frames, outside the "
                f"{lo:.0%}-{hi:.0%} target" for s in self.stats.values()
                if s.frames and not lo <= s.collision_fraction <= hi]

    @property
    def partial(self) -> bool:
        return self.checked is not None and self.checked < (self.total or 0)

    @property
    def ok(self) -> bool:
        return not self.problems and not self.partial


def _check_episode(archive: Archive, j: int, stats: ScenarioStats, problems: list) -> None:
    where = f"{archive.path}: episode {j}"
    try:
        ep = archive.episode(j, fields=archive.fields)  # optional extra fields too
    except DatasetError as err:
        problems.append(str(err))
        return
    for key, value in ep.items():
        if key != "scenario" and value.dtype.kind == "f" and not np.all(np.isfinite(value)):
            problems.append(f"{where}: field {key} has {int(np.sum(~np.isfinite(value)))} non-finite values")
    valid = np.asarray(ep["contact_valid"])
    mode = np.asarray(ep["contact_mode"])
    if mode.size and (mode.min() < 0 or mode.max() > 3):
        problems.append(f"{where}: contact_mode outside 0..3 (min {mode.min()}, max {mode.max()})")
    if np.any((mode == 0) == valid):
        bad = int(np.sum((mode == 0) == valid))
        problems.append(f"{where}: {bad} contact slots have mode 0 ('none') while valid, or a mode while not valid")
    force = np.asarray(ep["contact_force"], dtype=np.float64)
    mags = np.linalg.norm(force, axis=-1)[valid]
    stats.magnitudes.append(mags[np.isfinite(mags)].astype(np.float32))
    stats.valid_contacts += int(valid.sum())
    stats.collision_frames += int(np.asarray(ep["collision"]).sum())
    stats.frames += int(valid.shape[0])
    stats.episodes += 1


def check_archive(path, stats: dict, problems: list, check_crc: bool = True) -> None:
    """Checks one archive, adding to ``stats`` (by scenario) and ``problems`` (strings)."""
    path = Path(path)
    try:
        archive = Archive(path)
    except DatasetError as err:
        problems.append(str(err))
        return
    with archive:
        meta = archive.metadata
        scen = stats.setdefault(archive.scenario, ScenarioStats(archive.scenario))
        scen.archives += 1
        scen.indices.append(archive.index)
        scen.redraws += int(meta.get("diverged_redraws", 0))
        gen = meta.get("generation") or {}
        if gen.get("episodes_per_scenario") and gen.get("episodes_per_archive"):
            expected = math.ceil(gen["episodes_per_scenario"] / gen["episodes_per_archive"])
            scen.expected_archives = max(scen.expected_archives or 0, expected)
        if check_crc:
            try:
                with zipfile.ZipFile(path) as zf:
                    bad = zf.testzip()
                if bad is not None:
                    problems.append(f"{path}: member {bad} fails its CRC check (corrupt data)")
                    return
            except (zipfile.BadZipFile, OSError, EOFError) as err:
                problems.append(f"{path}: cannot read members: {err}")
                return
        for j in range(archive.num_episodes):
            _check_episode(archive, j, scen, problems)
        if len(meta.get("seeds", [])) != archive.num_episodes:
            problems.append(f"{path}: metadata has {len(meta.get('seeds', []))} seeds for {archive.num_episodes} episodes")
        for name in archive.token_names:
            try:
                tokens = archive.tokens(name)
            except DatasetError as err:
                problems.append(str(err))
                continue
            if name == "segment_ids.bin":
                want = np.repeat(np.arange(archive.num_episodes, dtype=np.uint32), meta["frames_per_episode"])
                if tokens.shape != want.shape or not np.array_equal(tokens, want):
                    problems.append(f"{path}: segment_ids.bin disagrees with the metadata's segmentation")


def _check_one(path, check_crc: bool) -> tuple[dict, list]:
    stats: dict = {}
    problems: list = []
    check_archive(path, stats, problems, check_crc)
    return stats, problems


def _ignore_sigint() -> None:
    # Workers leave Ctrl-C / SIGTERM to the parent, which prints the partial table.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def _check_archives(paths: list, check_crc: bool, jobs: int):
    """Yields ``(stats, problems)`` per archive, in the order of ``paths``."""
    if jobs <= 1 or len(paths) <= 1:
        for path in paths:
            yield _check_one(path, check_crc)
        return
    # spawn, not fork: the caller may hold JAX's threads (experiments.demo), which fork can deadlock.
    context = multiprocessing.get_context("spawn")
    pool = concurrent.futures.ProcessPoolExecutor(min(jobs, len(paths)), mp_context=context,
                                                  initializer=_ignore_sigint)
    try:
        futures = [pool.submit(_check_one, path, check_crc) for path in paths]
        for future in futures:
            yield future.result()
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


def validate_dataset(root, check_crc: bool = True, scenarios: Sequence[str] | None = None,
                     jobs: int = 1) -> Report:
    """Checks every archive under ``root`` (see the module docstring); ``jobs`` worker processes
    check archives in parallel (1: in this process)."""
    root = Path(root)
    stats: dict = {}
    problems: list = []
    if not root.is_dir():
        return Report(root, stats, [f"{root}: not a folder"])
    paths = []
    for entry in sorted(root.iterdir()):
        if entry.name.endswith(".zip") and layout.parse_archive_name(entry.name) is None:
            problems.append(f"{entry}: not an archive name of the layout (<scenario>_<NN>.zip)")
        elif layout.parse_archive_name(entry.name) is not None:
            stem = layout.parse_archive_name(entry.name)[0]
            if scenarios is None or stem in {layout.scenario_stem(s) for s in scenarios}:
                paths.append(entry)
    if not paths:
        problems.append(f"{root}: no archives")
    checked = 0
    try:
        for archive_stats, archive_problems in _check_archives(paths, check_crc, jobs):
            for name, scen in archive_stats.items():
                stats.setdefault(name, ScenarioStats(name)).merge(scen)
            problems += archive_problems
            checked += 1
    except KeyboardInterrupt:
        # Only the archives finished so far are summarized; the missing-archive check below would
        # call every unchecked one missing, so it is skipped.
        return Report(root, stats, problems, checked=checked, total=len(paths))
    present: dict = {}
    for path in paths:  # by file name: an unreadable archive is a problem, not a missing one
        stem, index = layout.parse_archive_name(path.name)
        present.setdefault(stem, set()).add(index)
    for scen in stats.values():
        if scen.expected_archives is not None:
            found = present.get(layout.scenario_stem(scen.scenario), set())
            missing = sorted(set(range(scen.expected_archives)) - found)
            if missing:
                names = [layout.archive_name(scen.scenario, i) for i in missing]
                problems.append(f"{root}: scenario {scen.scenario} lacks archives {names} "
                                f"(incomplete: re-run data_gen to resume)")
    return Report(root, stats, problems)


def format_summary(report: Report) -> str:
    head = (f"{'scenario':<18} {'archives':>8} {'episodes':>8} {'frames':>8} {'collision':>9} "
            f"{'contacts/frame':>14} {'|f| mean N':>10} {'|f| p95 N':>10} {'redraws':>7}")
    lines = [f"DreamerBench at {report.root}", head, "-" * len(head)]
    if report.partial:
        lines.insert(1, f"PARTIAL: interrupted after {report.checked} of {report.total} archives")
    totals = ScenarioStats("total")
    for name in sorted(report.stats):
        s = report.stats[name]
        mean, p95 = s.force_stats()
        lines.append(f"{name:<18} {s.archives:>8} {s.episodes:>8} {s.frames:>8} {s.collision_fraction:>9.1%} "
                     f"{s.contacts_per_frame:>14.2f} {mean:>10.3f} {p95:>10.3f} {s.redraws:>7}")
        totals.merge(s)
    if len(report.stats) > 1:
        mean, p95 = totals.force_stats()
        lines.append(f"{'all':<18} {totals.archives:>8} {totals.episodes:>8} {totals.frames:>8} "
                     f"{totals.collision_fraction:>9.1%} {totals.contacts_per_frame:>14.2f} {mean:>10.3f} "
                     f"{p95:>10.3f} {totals.redraws:>7}")
    for warning in report.warnings:
        lines.append(f"note: {warning}")
    if report.problems:
        lines.append(f"PROBLEMS ({len(report.problems)}):")
        lines += [f"  - {p}" for p in report.problems]
    if report.partial:
        lines.append(f"INCOMPLETE: {report.total - report.checked} archives not checked")
    elif not report.problems:
        lines.append("OK: every archive agrees with its metadata")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m data_gen.validate", description=__doc__.split("\n")[0])
    parser.add_argument("root", help="dataset folder holding <scenario>_<NN>.zip archives")
    parser.add_argument("--no-crc", action="store_true", help="skip the zip CRC pass (faster on big archives)")
    parser.add_argument("--scenarios", default=None, help="comma-separated scenarios to check (default: all)")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                        help="worker processes checking archives in parallel (default: one per core)")
    args = parser.parse_args(argv)
    if args.jobs < 1:
        parser.error(f"--jobs must be >= 1, got {args.jobs}")
    scenarios = args.scenarios.split(",") if args.scenarios else None
    # A time limit's SIGTERM becomes KeyboardInterrupt, so the partial table is still printed.
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    report = validate_dataset(args.root, check_crc=not args.no_crc, scenarios=scenarios, jobs=args.jobs)
    print(format_summary(report), flush=True)
    return 2 if report.partial else 0 if report.ok else 1


if __name__ == "__main__":
    sys.exit(main())
