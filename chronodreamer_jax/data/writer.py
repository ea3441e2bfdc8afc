"""Deterministic, atomic writing of DreamerBench archives and of their token files.

Archives are plain zip files that any zip tool reads, written so that:
  * the same arrays give byte-identical archives: fixed timestamps (1980-01-01), fixed
    permissions and creator system, members in a fixed order (episodes in order, fields sorted,
    token files sorted, ``metadata.json`` last), JSON with sorted keys;
  * every write is atomic: the archive is written to a hidden temporary file in the same folder
    (``.<name>.<pid>.tmp``), fsynced, then renamed over the destination with ``os.replace``, so an
    interrupted run leaves either the previous archive or none, never a partial one;
  * uncompressed (ZIP_STORED) members start at a 64-byte aligned offset (padding in a private
    extra field, id 0x6470), so ``np.memmap`` maps them in place with aligned data; token files are
    always stored this way. Episode arrays are deflated by default (images compress well) and can be
    stored too (``compression="stored"``), in which case the reader maps them as well.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import os
import shutil
import struct
import zipfile
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

from chronodreamer_jax.data import layout
from chronodreamer_jax.data.layout import DatasetError

ZIP_DATE = (1980, 1, 1, 0, 0, 0)
ALIGN = 64
PAD_EXTRA_ID = 0x6470
_CHUNK = 1 << 24
COMPRESSIONS = {"stored": zipfile.ZIP_STORED, "deflate": zipfile.ZIP_DEFLATED}


# ---------------------------------------------------------------------------------------------
# Atomic files.


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def temp_path_for(path: Path) -> Path:
    """The temporary file an atomic write of ``path`` uses (hidden, in the same folder)."""
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


@contextlib.contextmanager
def atomic_path(path) -> Iterator[Path]:
    """Yields a temporary path next to ``path``; on success fsyncs it and renames it to ``path``.

    On an exception the temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    tmp = temp_path_for(path)
    try:
        yield tmp
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def remove_stale_temps(folder) -> list[Path]:
    """Removes temporary files of atomic writes whose writing process is gone; returns them."""
    removed = []
    folder = Path(folder)
    if not folder.is_dir():
        return removed
    for entry in folder.iterdir():
        parts = entry.name.rsplit(".", 2)
        if not (entry.name.startswith(".") and len(parts) == 3 and parts[2] == "tmp" and parts[1].isdigit()):
            continue
        pid = int(parts[1])
        alive = pid == os.getpid()
        if not alive:
            try:
                os.kill(pid, 0)
                alive = True
            except ProcessLookupError:
                alive = False
            except PermissionError:
                alive = True
        if not alive:
            with contextlib.suppress(FileNotFoundError):
                entry.unlink()
            removed.append(entry)
    return removed


# ---------------------------------------------------------------------------------------------
# Members.


def to_json(value: Any) -> Any:
    """Converts numpy scalars/arrays, tuples and paths to plain JSON values, recursively."""
    if isinstance(value, Mapping):
        return {str(k): to_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_json(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, float) and not np.isfinite(value):
        return str(value)
    return value


def dump_json(value: Any) -> bytes:
    return (json.dumps(to_json(value), indent=1, sort_keys=True, allow_nan=False) + "\n").encode("utf-8")


def _zipinfo(name: str, compress_type: int, level: int | None) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo(name, date_time=ZIP_DATE)
    info.compress_type = compress_type
    info.create_system = 3
    info.external_attr = 0o644 << 16
    if compress_type != zipfile.ZIP_STORED and level is not None:
        for attr in ("compress_level", "_compresslevel"):  # Python >= 3.13, then <= 3.12
            try:
                setattr(info, attr, level)
                break
            except AttributeError:
                pass
    return info


def write_member(zf: zipfile.ZipFile, name: str, chunks, size: int, compression: str = "stored",
                 level: int | None = None) -> zipfile.ZipInfo:
    """Writes one member of ``size`` bytes from an iterable of byte chunks.

    A stored member's data starts at a multiple of ALIGN bytes in the file.
    """
    compress_type = COMPRESSIONS[compression]
    info = _zipinfo(name, compress_type, level)
    info.file_size = size
    zip64 = size * 1.05 > zipfile.ZIP64_LIMIT  # zipfile's own rule, made explicit
    if compress_type == zipfile.ZIP_STORED:
        offset = zf.start_dir  # where zipfile puts the next local header
        fixed = 30 + len(name.encode("utf-8")) + (20 if zip64 else 0) + 4
        pad = (-(offset + fixed)) % ALIGN
        info.extra = struct.pack("<HH", PAD_EXTRA_ID, pad) + b"\0" * pad
    written = 0
    with zf.open(info, "w", force_zip64=zip64) as handle:
        for chunk in chunks:
            handle.write(chunk)
            written += len(chunk)
    if written != size:
        raise RuntimeError(f"member {name}: wrote {written} bytes, announced {size}")
    return info


def npy_header(array: np.ndarray) -> bytes:
    stream = io.BytesIO()
    np.lib.format.write_array_header_1_0(stream, np.lib.format.header_data_from_array_1_0(array))
    return stream.getvalue()


def _array_chunks(header: bytes, array: np.ndarray):
    yield header
    flat = memoryview(array.reshape(-1).view(np.uint8)) if array.size else memoryview(b"")
    for start in range(0, len(flat), _CHUNK):
        yield flat[start:start + _CHUNK]


def write_array(zf: zipfile.ZipFile, name: str, array: np.ndarray, compression: str, level: int | None):
    array = np.ascontiguousarray(array)
    header = npy_header(array)
    return write_member(zf, name, _array_chunks(header, array), len(header) + array.nbytes, compression, level)


def member_data_offset(handle, info: zipfile.ZipInfo) -> int:
    """File offset of a member's data (after its local header)."""
    handle.seek(info.header_offset)
    local = handle.read(30)
    if len(local) != 30 or local[:4] != b"PK\x03\x04":
        raise zipfile.BadZipFile(f"bad local header of member {info.filename}")
    name_len, extra_len = struct.unpack("<HH", local[26:30])
    return info.header_offset + 30 + name_len + extra_len


# ---------------------------------------------------------------------------------------------
# Archives.


class ArchiveWriter:
    """Writes one archive atomically: ``add_episode`` for each episode, then ``finish(metadata)``.

    Use as a context manager; leaving it by an exception (or without ``finish``) removes the
    temporary file and leaves any previous archive at ``path`` untouched.

    ``finish`` completes the metadata with what the arrays determine (episodes, frames, fields
    with shapes and dtypes, segmentation, resolution, camera intrinsics) and writes it last.
    """

    def __init__(self, path, compression: str = "deflate", level: int | None = 1):
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {sorted(COMPRESSIONS)}, got {compression!r}")
        self.path = Path(path)
        self.compression = compression
        self.level = level if compression != "stored" else None
        self._atomic = None
        self._zf = None
        self._frames: list[int] = []
        self._fields: dict[str, dict] | None = None
        self._dims: dict[str, int] | None = None
        self._intrinsics: list[np.ndarray] = []
        self._done = False

    def __enter__(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._atomic = atomic_path(self.path)
        tmp = self._atomic.__enter__()
        self._zf = zipfile.ZipFile(tmp, "w", allowZip64=True)
        return self

    def __exit__(self, exc_type, exc, tb):
        if self._done or self._atomic is None:
            return False
        unfinished = exc_type is None
        if unfinished:
            exc_type, exc = RuntimeError, RuntimeError(f"{self.path}: writer closed without finish()")
        self.abort(exc_type, exc, tb)
        if unfinished:
            raise exc
        return False

    def abort(self, exc_type=RuntimeError, exc=None, tb=None) -> None:
        """Discards the archive being written (removes the temporary file); idempotent."""
        if self._done or self._atomic is None:
            return
        if self._zf is not None:
            with contextlib.suppress(Exception):
                self._zf.close()
            self._zf = None
        atomic, self._atomic = self._atomic, None
        with contextlib.suppress(BaseException):
            atomic.__exit__(exc_type, exc or exc_type("aborted"), tb)

    @property
    def num_episodes(self) -> int:
        return len(self._frames)

    def add_episode(self, episode: Mapping[str, np.ndarray]) -> int:
        """Checks and writes one episode; returns its index.

        The EPISODE_SCHEMA fields are required; any other array with the same leading T (an
        optional field such as ``reward``) is stored too and listed in the metadata's fields.
        """
        index = len(self._frames)
        where = f"{self.path} episode {index}"
        frames, dims = layout.resolve_dims(episode, where)
        arrays = {k: layout.coerce_field(k, episode[k], where) for k in layout.EPISODE_KEYS}
        for key in sorted(set(episode) - set(layout.EPISODE_KEYS)):
            if not isinstance(key, str) or not key.isidentifier():
                raise ValueError(f"{where}: extra field name {key!r} must be an identifier")
            extra = np.ascontiguousarray(episode[key])
            if extra.dtype.hasobject or extra.ndim < 1 or extra.shape[0] != frames:
                raise ValueError(f"{where}: extra field {key!r} must be a numeric array with {frames} frames "
                                 f"first, got {extra.dtype} {extra.shape}")
            arrays[key] = extra
        specs = {k: {"dtype": str(a.dtype), "shape": list(a.shape)} for k, a in arrays.items()}
        if self._dims is None:
            self._dims, self._fields = dims, specs
        if specs != self._fields:
            differ = sorted(k for k in set(specs) | set(self._fields) if specs.get(k) != self._fields.get(k))
            raise ValueError(f"{where}: fields {differ} differ from episode 0's "
                             f"({[specs.get(k) for k in differ]} vs {[self._fields.get(k) for k in differ]}); "
                             "an archive holds episodes of equal fields and shapes")
        for key in sorted(arrays):
            write_array(self._zf, layout.episode_member(index, key), arrays[key], self.compression, self.level)
        self._frames.append(frames)
        self._intrinsics.append(arrays["intrinsics"])
        return index

    def finish(self, metadata: Mapping[str, Any]) -> dict:
        """Writes ``metadata.json`` (``metadata`` plus the derived entries) and commits the file."""
        if not self._frames:
            raise ValueError(f"{self.path}: an archive needs at least one episode")
        meta = copy.deepcopy(dict(metadata))
        frames = self._frames[0]
        seeds = list(meta.get("seeds", [None] * len(self._frames)))
        if len(seeds) != len(self._frames):
            raise ValueError(f"{self.path}: {len(seeds)} seeds for {len(self._frames)} episodes")
        intr = np.stack(self._intrinsics)
        meta.update({
            "format": layout.FORMAT_NAME,
            "format_version": layout.FORMAT_VERSION,
            "episodes": len(self._frames),
            "frames_per_episode": frames,
            "total_frames": frames * len(self._frames),
            "resolution": [self._dims["H"], self._dims["W"]],
            "fields": self._fields,
            "segments": [
                {"episode": j, "start": j * frames, "end": (j + 1) * frames, "seed": seeds[j]}
                for j in range(len(self._frames))
            ],
            "camera_intrinsics": {
                "ego": [float(v) for v in intr[0, 0]],
                "order": ["fx", "fy", "cx", "cy"],
                "constant": bool(np.all(intr == intr[0, 0])),
            },
            "compression": self.compression,
            "tokens": meta.get("tokens", {}),
        })
        data = dump_json(meta)
        write_member(self._zf, layout.METADATA_NAME, [data], len(data), "stored")
        self._zf.close()
        self._zf = None
        self._atomic.__exit__(None, None, None)
        self._done = True
        return json.loads(data)


def write_archive(path, episodes, metadata: Mapping[str, Any], compression: str = "deflate",
                  level: int | None = 1) -> dict:
    """Writes ``episodes`` (list of field dicts) and ``metadata`` to ``path`` atomically."""
    with ArchiveWriter(path, compression, level) as writer:
        for episode in episodes:
            writer.add_episode(episode)
        return writer.finish(metadata)


def _deep_update(base: dict, updates: Mapping) -> dict:
    for key, value in updates.items():
        if isinstance(value, Mapping) and isinstance(base.get(key), dict):
            _deep_update(base[key], value)
        else:
            base[key] = copy.deepcopy(value)
    return base


def _as_tokens(name: str, value, frames: int, where) -> np.ndarray:
    array = np.asarray(value)
    if array.dtype.kind not in "iu":
        raise ValueError(f"{where}: token file {name} must hold integers, got dtype {array.dtype}")
    if array.ndim < 1 or array.shape[0] != frames:
        raise ValueError(f"{where}: token file {name} has shape {array.shape}; its leading axis must be "
                         f"the archive's {frames} frames")
    if array.size and (array.min() < 0 or array.max() > np.iinfo(np.uint32).max):
        raise ValueError(f"{where}: token file {name} has values outside uint32")
    return np.ascontiguousarray(array.astype("<u4", copy=False))


def _token_chunks(array: np.ndarray):
    flat = memoryview(array.reshape(-1).view(np.uint8)) if array.size else memoryview(b"")
    for start in range(0, len(flat), _CHUNK):
        yield flat[start:start + _CHUNK]


def add_token_files(archive, tokens: Mapping[str, np.ndarray], metadata_updates: Mapping[str, Any] | None = None) -> dict:
    """Adds (or replaces) token files in an archive atomically; returns the new metadata.

    Args:
      archive: the archive's path.
      tokens: ``{"video.bin": array, ...}``: integer arrays whose leading axis is the archive's
        frames in concatenated order (``metadata["total_frames"]``), stored as raw little-endian
        uint32 (``segment_ids.bin``: shape (N,)). Their shapes go to ``metadata["tokens"]``.
      metadata_updates: merged into the metadata (nested dicts key by key), e.g. the token grid
        size S and codebook size K.

    The episode members are kept byte for byte; the token files (old ones kept unless replaced,
    all sorted by name) and the metadata are rewritten after them, in a copy that replaces the
    archive only once complete.
    """
    path = Path(archive)
    from chronodreamer_jax.data.reader import Archive

    source = Archive(path)
    meta = copy.deepcopy(source.metadata)
    frames = int(meta["total_frames"])
    new = {}
    for name, value in tokens.items():
        layout.check_token_name(name)
        new[name] = _as_tokens(name, value, frames, path)
    if "segment_ids.bin" in new and new["segment_ids.bin"].ndim != 1:
        raise ValueError(f"{path}: segment_ids.bin must have shape (N,), got {new['segment_ids.bin'].shape}")
    kept = {name: np.array(source.tokens(name)) for name in source.token_names if name not in new}
    source.close()
    all_tokens = {**kept, **new}
    meta.setdefault("tokens", {})
    for name, array in new.items():
        meta["tokens"][name] = {"dtype": layout.TOKEN_DTYPE, "shape": list(array.shape)}
    if metadata_updates:
        _deep_update(meta, metadata_updates)
    data = dump_json(meta)

    with atomic_path(path) as tmp:
        shutil.copyfile(path, tmp)
        with zipfile.ZipFile(tmp, "a", allowZip64=True) as zf:
            infos = zf.infolist()
            rewrite = {layout.METADATA_NAME, *source.token_names}
            cut = min(i.header_offset for i in infos if i.filename in rewrite)
            keep = [i for i in infos if i.header_offset < cut]
            if any(i.filename in rewrite for i in keep) or len(keep) + len(rewrite) != len(infos):
                raise DatasetError(path, "token files and metadata.json are not the archive's last members")
            # Drop the members after `cut` and append the new ones there: zipfile writes the next
            # member at start_dir and, in mode "a", truncates the file after the central directory.
            zf.filelist = keep
            zf.NameToInfo = {i.filename: i for i in keep}
            zf.start_dir = cut
            zf._didModify = True
            for name in sorted(all_tokens):
                array = all_tokens[name]
                write_member(zf, name, _token_chunks(array), array.nbytes, "stored")
            write_member(zf, layout.METADATA_NAME, [data], len(data), "stored")
    return json.loads(data)
