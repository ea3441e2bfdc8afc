"""DreamerBench on-disk layout: archive names, episode fields, token files, seeds, versions.

The paper's "File organization and pre-computed latents", concretely (docs/dataset.md):

  <root>/<scenario_stem>_<NN>.zip      one archive per (scenario, index); scenario_stem is the
                                        scenario with '-' -> '_' (flashlight_box_00.zip, as in
                                        the paper); NN counts from 00 (more digits past 99)
    epJJJJ/<field>.npy                  one .npy per episode field, JJJJ = episode within archive
    video.bin, contact_splat.bin,       token files (added later by the tokenizer): raw
    segment_ids.bin                     little-endian uint32, frames in concatenated order
    metadata.json                       always the last member

Dimension keys used in shapes: T = frames of one episode, N = frames of an archive (sum of T),
H, W = image size, J = joint channels, C = max contacts, F = friction coefficients.
"""

from __future__ import annotations

import hashlib
import os
import re
import subprocess
from pathlib import Path
from typing import Mapping

import numpy as np

FORMAT_NAME = "dreamerbench-jax"
FORMAT_VERSION = 1
METADATA_NAME = "metadata.json"

# Per-episode fields: name -> (dtype, trailing shape; str entries are named dimensions shared by
# every field and episode of an archive, ints are fixed). Every field has a leading T axis.
EPISODE_SCHEMA: dict[str, tuple[str, tuple]] = {
    "rgb_ego": ("uint8", ("H", "W", 3)),
    "rgb_side": ("uint8", ("H", "W", 3)),
    "contact_splat": ("uint8", ("H", "W", 3)),
    "q": ("float32", ("J",)),
    "qdot": ("float32", ("J",)),
    "action": ("float32", (3,)),
    "ee_target": ("float32", (3,)),
    "contact_pos": ("float32", ("C", 3)),
    "contact_force": ("float32", ("C", 3)),
    "contact_valid": ("bool", ("C",)),
    "contact_mode": ("int8", ("C",)),
    "contact_bodies": ("int32", ("C", 2)),
    "collision": ("bool", ()),
    "friction": ("float32", ("F",)),
    "cam_pos": ("float32", (3,)),
    "cam_R_cw": ("float32", (3, 3)),
    "intrinsics": ("float32", (4,)),
}
EPISODE_KEYS: tuple[str, ...] = tuple(EPISODE_SCHEMA)

# Token files: raw uint32, leading axis N (frames of the archive in concatenated order).
TOKEN_DTYPE = "uint32"
TOKEN_FILES: tuple[str, ...] = ("video.bin", "contact_splat.bin", "segment_ids.bin")
_TOKEN_NAME = re.compile(r"^[A-Za-z0-9_\-]+\.bin$")

CONTACT_MODES = {0: "none", 1: "sticking", 2: "sliding", 3: "separating"}

_ARCHIVE_NAME = re.compile(r"^([a-z0-9_]+)_(\d{2,})\.zip$")


class DatasetError(ValueError):
    """A problem with a DreamerBench archive; the message starts with the file it concerns."""

    def __init__(self, path, message: str):
        self.path = str(path)
        super().__init__(f"{path}: {message}")


def scenario_stem(scenario: str) -> str:
    """File-name form of a scenario: ``flashlight-box`` -> ``flashlight_box``."""
    stem = scenario.replace("-", "_")
    if not re.fullmatch(r"[a-z0-9_]+", stem):
        raise ValueError(f"scenario {scenario!r} has characters not allowed in archive names")
    return stem


def archive_name(scenario: str, index: int) -> str:
    """``archive_name("flashlight-box", 3) == "flashlight_box_03.zip"``."""
    if index < 0:
        raise ValueError(f"archive index must be >= 0, got {index}")
    return f"{scenario_stem(scenario)}_{index:02d}.zip"


def parse_archive_name(name: str) -> tuple[str, int] | None:
    """``"flashlight_box_03.zip" -> ("flashlight_box", 3)``; None for any other file name."""
    match = _ARCHIVE_NAME.match(name)
    if match is None:
        return None
    return match.group(1), int(match.group(2))


def episode_member(episode: int, field: str) -> str:
    """Zip member name of one episode field: ``ep0003/rgb_ego.npy``."""
    return f"ep{episode:04d}/{field}.npy"


def check_token_name(name: str) -> None:
    if not _TOKEN_NAME.match(name) or name == METADATA_NAME:
        raise ValueError(f"token file name {name!r} must look like 'video.bin' (letters, digits, _ or -, then .bin)")


def derive_seed(base_seed: int, scenario: str, episode: int, redraw: int = 0) -> int:
    """Seed of one episode from the config seed, scenario and episode index (31-bit, stable).

    A SHA-256 of the decimal fields, never Python's ``hash()`` (salted per process), so the same
    config gives the same seeds on every machine and run. ``redraw`` > 0 gives re-draw seeds.
    """
    text = f"dreamerbench:{int(base_seed)}:{scenario}:{int(episode)}:{int(redraw)}"
    digest = hashlib.sha256(text.encode("utf-8")).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF


def code_version() -> dict:
    """Package version plus the git commit of the source tree, when there is one."""
    from chronodreamer_jax import __version__

    version = {"package": __version__, "git_commit": None, "git_dirty": None}
    source = Path(__file__).resolve().parent
    env = dict(os.environ, GIT_OPTIONAL_LOCKS="0")  # read only: never refresh the index
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--verify", "-q", "HEAD"], cwd=source, env=env,
            capture_output=True, text=True, timeout=10,
        )
        if commit.returncode == 0 and commit.stdout.strip():
            version["git_commit"] = commit.stdout.strip()
            status = subprocess.run(
                ["git", "status", "--porcelain", "--untracked-files=no"], cwd=source, env=env,
                capture_output=True, text=True, timeout=30,
            )
            if status.returncode == 0:
                version["git_dirty"] = bool(status.stdout.strip())
    except (OSError, subprocess.SubprocessError):
        pass
    return version


def resolve_dims(arrays: Mapping[str, np.ndarray], where: str) -> tuple[int, dict[str, int]]:
    """Checks one episode's arrays against EPISODE_SCHEMA; returns (T, named dims).

    Raises ValueError naming ``where`` and the field on a missing field, a wrong rank, a fixed
    dimension that differs, a named dimension that disagrees between fields, or unequal T.
    """
    missing = [k for k in EPISODE_KEYS if k not in arrays]
    if missing:
        raise ValueError(f"{where}: missing episode fields {missing}")
    frames = None
    dims: dict[str, int] = {}
    for key, (_, trailing) in EPISODE_SCHEMA.items():
        shape = np.shape(arrays[key])
        if len(shape) != 1 + len(trailing):
            raise ValueError(f"{where}: field {key!r} has shape {shape}, expected (T, {', '.join(map(str, trailing))})")
        if frames is None:
            frames = shape[0]
        elif shape[0] != frames:
            raise ValueError(f"{where}: field {key!r} has {shape[0]} frames, other fields {frames}")
        for size, spec in zip(shape[1:], trailing):
            if isinstance(spec, int):
                if size != spec:
                    raise ValueError(f"{where}: field {key!r} has shape {shape}, expected (T, {', '.join(map(str, trailing))})")
            elif dims.setdefault(spec, size) != size:
                raise ValueError(f"{where}: field {key!r} has {spec}={size}, other fields {spec}={dims[spec]}")
    if not frames:
        raise ValueError(f"{where}: episode has no frames")
    return int(frames), dims


def coerce_field(key: str, value, where: str) -> np.ndarray:
    """Returns ``value`` as a C-contiguous array of the schema dtype of ``key``.

    Floats are cast to float32; integer and bool fields only when no value changes.
    """
    dtype = np.dtype(EPISODE_SCHEMA[key][0])
    array = np.asarray(value)
    if array.dtype != dtype:
        if dtype.kind == "f" and array.dtype.kind in "fiub":
            array = array.astype(dtype)
        else:
            cast = array.astype(dtype)
            if array.dtype.kind not in "iub" or not np.array_equal(cast, array):
                raise ValueError(f"{where}: field {key!r} has dtype {array.dtype}, expected {dtype}")
            array = cast
    return np.ascontiguousarray(array)
