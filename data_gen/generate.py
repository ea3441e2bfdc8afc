"""Generating DreamerBench: config -> SimConfig, archive plan, resumable atomic generation.

The simulator is reached through a *backend*: any object with ``SimConfig`` (a dataclass with
``demo()`` / ``paper()``), ``SCENARIOS`` and ``record_episodes(scenario, cfg, seeds, progress)``
(whose info names, per diverged seed, the requested episode it was drawn for); the default is ``chronodreamer_jax.sim`` (imported only when needed, so the tests can inject a fake
one and need no MJX).

Batching: the episodes of consecutive archives of one scenario that are still to do are
simulated together, ``batch_size`` per ``record_episodes`` call (a call is one scene, so it never
spans two scenarios), and split back into their archives; with ``episodes_per_archive <
batch_size`` the simulator thus fills its batch instead of padding it. Episode seeds do not
depend on the batching, and neither does the metadata (``generation.batch_size`` records the
config's value, as before): a dataset is the same, byte for byte, as one generated with calls
that each hold episodes of one archive only. A redraw (``diverged_seeds``) is attributed to the
archive of the episode it was drawn for; an archive is committed as soon as its last
episode has been written.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import hashlib
import importlib
import math
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable, Iterable, Sequence

from chronodreamer_jax.config import apply_overrides
from chronodreamer_jax.data import layout
from chronodreamer_jax.data.layout import DatasetError
from chronodreamer_jax.data.reader import Archive
from chronodreamer_jax.data.writer import ArchiveWriter, dump_json, remove_stale_temps, to_json
from data_gen.configs import get_config

_SCALARS = (bool, int, float, str, type(None))
# SimConfig fields the top level of the data config owns.
_TOP_LEVEL_SIM_KEYS = ("batch_size",)


def default_backend():
    """``chronodreamer_jax.sim``; its import chatter (mujoco-mjx prints "Failed to import warp"
    on stdout) goes to stderr so that stdout stays machine-readable (``--print-config``)."""
    with contextlib.redirect_stdout(sys.stderr):
        return importlib.import_module("chronodreamer_jax.sim")


# ---------------------------------------------------------------------------------------------
# Config.


def _section(obj) -> dict:
    """A dataclass's overridable fields as a nested dict (scalars, tuples of scalars, dataclasses)."""
    out = {}
    for field in dataclasses.fields(obj):
        value = getattr(obj, field.name)
        if dataclasses.is_dataclass(value):
            out[field.name] = _section(value)
        elif isinstance(value, _SCALARS):
            out[field.name] = value
        elif isinstance(value, (tuple, list)) and all(isinstance(v, _SCALARS) for v in value):
            out[field.name] = type(value)(value)
    return out


def sim_preset(backend, name: str):
    factory = getattr(backend.SimConfig, name, None)
    if name not in ("demo", "paper") or factory is None:
        raise ValueError(f"sim_preset must be 'demo' or 'paper', got {name!r}")
    return factory()


def load_config(config: str | dict, overrides: Sequence[str] = (), backend=None) -> dict:
    """The data config with its ``sim`` section expanded to all SimConfig fields and the
    ``--set`` overrides applied (unknown keys and wrong types raise ValueError)."""
    base = get_config(config) if isinstance(config, str) else dict(config)
    overrides = list(overrides)
    # The preset decides which sim fields exist, so apply a sim_preset override first.
    preset_overrides = [o for o in overrides if o.split("=", 1)[0].strip() == "sim_preset"]
    base = apply_overrides(base, preset_overrides)
    backend = backend or default_backend()
    expanded = _section(sim_preset(backend, base["sim_preset"]))
    for key in _TOP_LEVEL_SIM_KEYS:
        expanded.pop(key, None)
    given = base.get("sim") or {}
    base["sim"] = apply_overrides(expanded, [f"{k}={v!r}" for k, v in _flatten(given)])
    result = apply_overrides(base, overrides)
    _check_config(result)
    return result


def _flatten(tree: dict, prefix: str = ""):
    for key, value in tree.items():
        if isinstance(value, dict):
            yield from _flatten(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


def _check_config(config: dict) -> None:
    problems = []
    for key in ("episodes_per_scenario", "episodes_per_archive", "batch_size"):
        if not isinstance(config[key], int) or config[key] < 1:
            problems.append(f"{key} must be an int >= 1, got {config[key]!r}")
    if config["compression"] not in ("deflate", "stored"):
        problems.append(f"compression must be 'deflate' or 'stored', got {config['compression']!r}")
    if not 0 <= config["compress_level"] <= 9:
        problems.append(f"compress_level must be in 0..9, got {config['compress_level']}")
    if problems:
        raise ValueError("invalid data config: " + "; ".join(problems))


def build_sim_config(config: dict, backend=None):
    """SimConfig = the preset with the ``sim`` section's changes (and ``batch_size``) applied.

    Uses ``SimConfig.replace`` when the class has one (it rescales the splat with the image
    size), then applies changed ``splat`` entries on top of the resulting splat config.
    """
    backend = backend or default_backend()
    preset = sim_preset(backend, config["sim_preset"])
    reference = _section(preset)
    changes, splat_changes = {}, {}
    for key, value in config["sim"].items():
        if isinstance(value, dict):
            sub = {k: v for k, v in value.items() if reference[key].get(k) != v}
            if sub:
                splat_changes[key] = sub
        elif reference.get(key) != value:
            changes[key] = tuple(value) if isinstance(reference.get(key), tuple) else value
    changes["batch_size"] = config["batch_size"]
    replace = getattr(preset, "replace", None)
    cfg = replace(**changes) if callable(replace) else dataclasses.replace(preset, **changes)
    nested = {k: dataclasses.replace(getattr(cfg, k), **v) for k, v in splat_changes.items()}
    return dataclasses.replace(cfg, **nested) if nested else cfg


# ---------------------------------------------------------------------------------------------
# Plan.


@dataclasses.dataclass(frozen=True)
class ArchivePlan:
    scenario: str
    index: int
    episodes: tuple[int, ...]  # episode indices within the scenario
    seeds: tuple[int, ...]  # requested seeds, one per episode

    @property
    def name(self) -> str:
        return layout.archive_name(self.scenario, self.index)


def plan_archives(config: dict, scenarios: Iterable[str]) -> list[ArchivePlan]:
    plans = []
    per = config["episodes_per_archive"]
    total = config["episodes_per_scenario"]
    for scenario in scenarios:
        for index in range(math.ceil(total / per)):
            episodes = tuple(range(index * per, min(total, (index + 1) * per)))
            seeds = tuple(layout.derive_seed(config["seed"], scenario, e) for e in episodes)
            plans.append(ArchivePlan(scenario, index, episodes, seeds))
    return plans


def fingerprint(plan: ArchivePlan, config: dict, sim_cfg) -> str:
    """What an archive's content depends on; a resumed run skips archives whose print matches."""
    content = {
        "format_version": layout.FORMAT_VERSION,
        "scenario": plan.scenario,
        "archive_index": plan.index,
        "episodes": plan.episodes,
        "seeds": plan.seeds,
        "sim": to_json(dataclasses.asdict(sim_cfg)),
        "compression": config["compression"],
        "compress_level": config["compress_level"],
    }
    return hashlib.sha256(dump_json(content)).hexdigest()


# ---------------------------------------------------------------------------------------------
# Generation.


class _Progress:
    """A tqdm bar over frames (frames/s, ETA) with the episode count in its description."""

    def __init__(self, total_frames: int, total_episodes: int, enabled: bool):
        self.episodes_total = total_episodes
        self.episodes = 0
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total_frames, unit="frame", dynamic_ncols=True,
                            desc=self._desc(), file=sys.stderr, smoothing=0.1)

    def _desc(self) -> str:
        return f"episodes {self.episodes}/{self.episodes_total}"

    def call(self, expected_frames: int) -> Callable[[int], None]:
        """A record_episodes progress callback: ``report(n)`` with n frames simulated since the
        previous report (an increment); capped at the call's frames (re-drawn episodes add more)."""
        state = {"done": 0}

        def report(frames):
            step = max(0, min(int(frames), expected_frames - state["done"]))
            if self.bar is not None and step:
                self.bar.update(step)
            state["done"] += step

        def finish(episodes: int):
            report(expected_frames - state["done"])
            self.episodes += episodes
            if self.bar is not None:
                self.bar.set_description_str(self._desc())

        report.finish = finish
        return report

    def note(self, text: str) -> None:
        if self.bar is not None:
            self.bar.write(text, file=sys.stderr)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


# record_episodes info entries that differ from call to call (summed up separately or, like
# timings, left out: archives must not depend on the machine's speed).
_PER_CALL_INFO = ("seeds", "requested_seeds", "diverged_redraws", "diverged_seeds", "diverged_episodes",
                  "collision_fraction")


def _jsonable_info(info: dict) -> dict:
    """The static part of a record_episodes info dict (scenario, names, rates ...), as JSON."""
    out = {}
    for key, value in info.items():
        if key in _PER_CALL_INFO or key.endswith("_seconds"):
            continue
        try:
            dump_json(value)
            out[key] = to_json(value)
        except (TypeError, ValueError):
            out[key] = repr(value)
    return out


def _start_compiles(backend, scenarios: Sequence[str], sim_cfg) -> dict:
    """Starts compiling the recording step of every scenario after the first in ``scenarios`` (in
    call order) in background threads, when the backend has ``precompile``; returns scenario ->
    future. The first scenario compiles on its first call as before, while the others compile
    beside it and beside the simulation; each one's future is awaited before its first call."""
    order = list(dict.fromkeys(scenarios))[1:]
    precompile = getattr(backend, "precompile", None)
    if precompile is None or not order:
        return {}
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=len(order), thread_name_prefix="compile")
    futures = {s: pool.submit(precompile, s, sim_cfg) for s in order}
    pool.shutdown(wait=False)
    return futures


def existing_archive_status(path: Path, print_: str) -> bool:
    """True if ``path`` is a complete archive made by this plan; False if absent.

    Raises DatasetError for an unreadable archive or one made with another config.
    """
    if not path.exists():
        return False
    try:
        with Archive(path) as archive:
            found = archive.metadata.get("generation", {}).get("fingerprint")
    except DatasetError as err:
        raise DatasetError(path, f"existing archive is unreadable ({err}); delete it to regenerate it") from None
    if found != print_:
        raise DatasetError(path, "existing archive was generated with another config or seed (its "
                                 "metadata's generation.fingerprint differs); use another --out or delete it")
    return True


def generate(config: dict, out, scenarios: Sequence[str] | None = None, backend=None,
             progress: bool = True, log: Callable[[str], None] = print) -> dict:
    """Generates every missing archive of ``scenarios`` (default: all) under ``out``.

    Returns {"written": [paths], "skipped": [paths], "seconds": s, "frames": n}.
    """
    backend = backend or default_backend()
    scenarios = list(backend.SCENARIOS if scenarios is None else scenarios)
    unknown = [s for s in scenarios if s not in backend.SCENARIOS]
    if unknown:
        raise ValueError(f"unknown scenarios {unknown}; known: {list(backend.SCENARIOS)}")
    sim_cfg = build_sim_config(config, backend)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for stale in remove_stale_temps(out):
        log(f"removed the unfinished {stale.name} of an interrupted run")

    plans = plan_archives(config, scenarios)
    prints = {p.name: fingerprint(p, config, sim_cfg) for p in plans}
    todo, skipped = [], []
    for plan in plans:
        (skipped if existing_archive_status(out / plan.name, prints[plan.name]) else todo).append(plan)
    if skipped:
        log(f"{len(skipped)} of {len(plans)} archives already complete in {out}; generating the other {len(todo)}")

    frames = sim_cfg.frames_per_episode
    batch_size = config["batch_size"]
    bar = _Progress(sum(len(p.episodes) for p in todo) * frames, sum(len(p.episodes) for p in todo), progress)
    written = []
    version = layout.code_version()
    start = time.perf_counter()
    pipe = _WritePipeline()
    states: dict[str, _ArchiveState] = {}  # archives with a writer open, not yet committed
    calls = pack_calls(todo, batch_size)
    compiles = _start_compiles(backend, [c[0][0].scenario for c in calls], sim_cfg)
    try:
        for call in calls:
            # Open (create the temporary file of) each archive before its first episode is simulated.
            for plan, _ in call:
                if plan.name not in states:
                    writer = pipe.open(ArchiveWriter(out / plan.name, config["compression"], config["compress_level"]))
                    states[plan.name] = _ArchiveState(plan, writer)
            scenario = call[0][0].scenario
            if scenario in compiles:
                try:  # wait for its compile rather than start a second one
                    compiles.pop(scenario).result()
                except Exception as err:
                    raise RuntimeError(f"compiling the recording step of {scenario} failed: {err}") from err
            seeds = [plan.seeds[pos] for plan, pos in call]
            report = bar.call(len(seeds) * frames)
            episodes, info = backend.record_episodes(scenario, sim_cfg, seeds, progress=report)
            if len(episodes) != len(seeds):
                raise RuntimeError(f"record_episodes returned {len(episodes)} episodes for {len(seeds)} seeds")
            used = [int(s) for s in info.get("seeds", seeds)]
            if len(used) != len(seeds):
                raise RuntimeError(f"record_episodes returned {len(used)} used seeds for {len(seeds)} seeds")
            for j, attempt, seed in _attribute_diverged(scenario, info, len(seeds)):
                plan, pos = call[j]
                # Sorted when the archive is complete into the order record_episodes reports when
                # the archive is simulated alone in calls of batch_size from its first episode
                # (call by call, then redraw round, then episode), so that diverged_seeds is the
                # same however the archive's episodes were spread over calls.
                states[plan.name].diverged.append(((pos // batch_size, attempt, pos), seed))
            segments, finished = [], []
            for lo, hi in _runs(call):
                state = states[call[lo][0].name]
                state.used_seeds += used[lo:hi]
                state.sim_info = state.sim_info or _jsonable_info(info)
                meta = None
                if len(state.used_seeds) == len(state.plan.seeds):
                    diverged = [seed for _, seed in sorted(state.diverged)]
                    meta = _archive_metadata(state.plan, config, sim_cfg, state.used_seeds, len(diverged), diverged,
                                             state.sim_info, version, prints[state.plan.name])
                    written.append(state.writer.path)
                    finished.append(state)
                segments.append((state.writer, episodes[lo:hi], meta))
            pipe.write(segments)  # on the writer thread; the next call starts now
            del episodes, segments
            report.finish(len(seeds))
            for state in finished:
                del states[state.plan.name]
                if state.diverged:
                    bar.note(f"{state.plan.name}: {len(state.diverged)} diverged episode(s) re-drawn from "
                             "derived seeds")
        pipe.close()
    except BaseException:
        pipe.abort()
        raise
    finally:
        bar.close()
    seconds = time.perf_counter() - start
    return {"written": written, "skipped": [out / p.name for p in skipped], "seconds": seconds,
            "frames": sum(len(p.episodes) for p in todo) * frames}


def pack_calls(todo: Sequence[ArchivePlan], batch_size: int) -> list[list[tuple[ArchivePlan, int]]]:
    """The ``record_episodes`` calls for ``todo``: lists of (archive, episode position in it).

    Consecutive archives of one scenario share calls of up to ``batch_size`` episodes, in archive
    then episode order, so the simulator pads only a scenario's last call; a call never holds
    two scenarios (it simulates one scene).
    """
    calls: list[list[tuple[ArchivePlan, int]]] = []
    current: list[tuple[ArchivePlan, int]] = []
    for plan in todo:
        if current and current[0][0].scenario != plan.scenario:
            calls.append(current)
            current = []
        for pos in range(len(plan.seeds)):
            if len(current) == batch_size:
                calls.append(current)
                current = []
            current.append((plan, pos))
    if current:
        calls.append(current)
    return calls


def _runs(call: list[tuple[ArchivePlan, int]]) -> list[tuple[int, int]]:
    """The [lo, hi) position ranges of a call that belong to one archive each, in order."""
    bounds = [j for j in range(1, len(call)) if call[j][0].name != call[j - 1][0].name]
    return list(zip([0, *bounds], [*bounds, len(call)]))


@dataclasses.dataclass
class _ArchiveState:
    """An archive being generated: its writer and what its simulated episodes reported so far."""

    plan: ArchivePlan
    writer: ArchiveWriter
    used_seeds: list[int] = dataclasses.field(default_factory=list)
    diverged: list[tuple[tuple[int, int, int], int]] = dataclasses.field(default_factory=list)  # (order key, seed)
    sim_info: dict | None = None


def _attribute_diverged(scenario: str, info: dict, num_seeds: int) -> list[tuple[int, int, int]]:
    """(position in the call, attempt, seed) of each diverged seed a record_episodes call reported
    (its ``diverged_episodes`` entries, one ``[position, attempt]`` per ``diverged_seeds`` entry)."""
    diverged = [int(s) for s in info.get("diverged_seeds", [])]
    count = int(info.get("diverged_redraws", len(diverged)))
    if count != len(diverged):
        raise RuntimeError(f"{scenario}: record_episodes reported {count} diverged redraws but "
                           f"{len(diverged)} diverged seeds")
    episodes = info.get("diverged_episodes", [])
    if len(episodes) != len(diverged) or not all(0 <= int(i) < num_seeds for i, _ in episodes):
        raise RuntimeError(f"{scenario}: record_episodes reported diverged episodes {episodes} for diverged "
                           f"seeds {diverged} of {num_seeds} requested seeds")
    return [(int(i), int(attempt), seed) for (i, attempt), seed in zip(episodes, diverged)]


class _Interrupted(Exception):
    pass


class _WritePipeline:
    """Compresses and writes archives on one background thread while the simulator computes the
    next batch (zlib and file I/O release the GIL). At most one batch waits to be written, so host
    memory holds about two batches. Writers are opened (their temporary file created) in the
    calling thread and then used only by the worker, one job at a time, in order.
    """

    def __init__(self):
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="archive-writer")
        self._pending = None
        self._writers: list[ArchiveWriter] = []
        self._stop_partial = threading.Event()  # stop jobs of archives not fully simulated
        self._stop = threading.Event()  # stop every job

    def open(self, writer: ArchiveWriter) -> ArchiveWriter:
        writer.__enter__()
        self._writers.append(writer)
        return writer

    def write(self, segments: list[tuple[ArchiveWriter, list, dict | None]]) -> None:
        """Queues one call's episodes as one job: per (writer, episodes, metadata) segment, in
        order, the episodes for ``writer``, then (``metadata`` given) its commit. One job per call
        (not per archive) so that the next call is not held up by the first archive's write."""
        self._wait()
        self._pending = self._pool.submit(self._job, segments)

    def _job(self, segments):
        for writer, episodes, metadata in segments:
            try:
                for episode in episodes:
                    if self._stop.is_set() or (metadata is None and self._stop_partial.is_set()):
                        raise _Interrupted(f"{writer.path}: interrupted")
                    writer.add_episode(episode)
                if metadata is not None:
                    writer.finish(metadata)
            except BaseException as err:
                writer.abort(type(err), err, None)
                raise

    def _wait(self) -> None:
        if self._pending is not None:
            pending, self._pending = self._pending, None
            pending.result()

    def close(self) -> None:
        """Waits for every queued write (re-raising a writer's error) and stops the thread."""
        try:
            self._wait()
        finally:
            self._pool.shutdown(wait=True)
        self._writers = [w for w in self._writers if not w._done]

    def abort(self) -> None:
        """After an error or Ctrl-C: lets a queued commit of a fully simulated archive finish (a
        second Ctrl-C stops it too, at the next episode), stops other writes, and removes every
        unfinished archive's temporary file."""
        self._stop_partial.set()
        try:
            while True:
                try:
                    if self._pending is not None:
                        concurrent.futures.wait([self._pending])
                    break
                except KeyboardInterrupt:
                    self._stop.set()
            self._pool.shutdown(wait=True)
        finally:
            for writer in self._writers:
                writer.abort()


def _archive_metadata(plan: ArchivePlan, config: dict, sim_cfg, used_seeds, redraws, diverged, sim_info,
                      version, print_) -> dict:
    sim = to_json(dataclasses.asdict(sim_cfg))
    return {
        "scenario": plan.scenario,
        "archive_index": plan.index,
        "frame_rate": float(sim_info.get("frame_rate", sim_cfg.frame_rate)),
        "substeps_per_frame": int(getattr(sim_cfg, "substeps_per_frame", 0)),
        "timestep": getattr(sim_cfg, "timestep", None),
        "max_contacts": int(getattr(sim_cfg, "max_contacts", 0)),
        "splat": sim.get("splat"),
        "sim": sim,
        "sim_info": sim_info,
        "seeds": used_seeds,
        "requested_seeds": list(plan.seeds),
        "diverged_redraws": redraws,
        "diverged_seeds": diverged,
        "code_version": version,
        "contact_modes": {str(k): v for k, v in layout.CONTACT_MODES.items()},
        "generation": {
            "seed": config["seed"],
            "scenario_episodes": list(plan.episodes),
            "episodes_per_scenario": config["episodes_per_scenario"],
            "episodes_per_archive": config["episodes_per_archive"],
            "batch_size": config["batch_size"],
            "fingerprint": print_,
        },
    }
