"""Reading DreamerBench: ``open_dataset(root)``, archives, episodes and token memory maps.

Uncompressed members (token files always; episode arrays when written with
``compression="stored"``) are returned as read-only ``np.memmap`` views of the archive file;
deflated episode arrays are read into memory (their CRC checked on the way).
Every problem raises ``DatasetError`` (a ValueError) whose message starts with the file.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Iterable

import numpy as np

from chronodreamer_jax.data import layout
from chronodreamer_jax.data.layout import DatasetError
from chronodreamer_jax.data.writer import member_data_offset

_MAX_NPY_HEADER = 65536 + 16
_REQUIRED = ("format", "format_version", "scenario", "archive_index", "episodes", "frames_per_episode",
             "total_frames", "fields", "segments", "tokens")


def _read_npy_header(handle):
    version = np.lib.format.read_magic(handle)
    if version == (1, 0):
        return np.lib.format.read_array_header_1_0(handle)
    if version == (2, 0):
        return np.lib.format.read_array_header_2_0(handle)
    raise ValueError(f".npy format version {version} is not supported")


class Archive:
    """One ``<scenario>_<NN>.zip``: its metadata, episodes and token files.

    Opening reads only the zip's central directory and ``metadata.json`` and checks that they
    agree (members present, member sizes equal to what the metadata's shapes and dtypes imply,
    segmentation contiguous); arrays are read on demand.
    """

    def __init__(self, path):
        self.path = Path(path)
        try:
            self._zip = zipfile.ZipFile(self.path, "r")
        except FileNotFoundError:
            raise DatasetError(self.path, "no such archive") from None
        except (zipfile.BadZipFile, OSError, EOFError, ValueError) as err:
            raise DatasetError(self.path, f"not a readable zip archive (corrupt or truncated): {err}") from None
        try:
            self._infos = {i.filename: i for i in self._zip.infolist()}
            self.metadata = self._read_metadata()
            self._check()
        except Exception:
            self._zip.close()
            raise
        self._offsets: dict[str, int] = {}

    # -- opening -----------------------------------------------------------------------------
    def _read_metadata(self) -> dict:
        if layout.METADATA_NAME not in self._infos:
            raise DatasetError(self.path, f"missing member {layout.METADATA_NAME}")
        try:
            meta = json.loads(self._zip.read(layout.METADATA_NAME).decode("utf-8"))
        except (zipfile.BadZipFile, OSError, EOFError, ValueError) as err:
            raise DatasetError(self.path, f"unreadable {layout.METADATA_NAME}: {err}") from None
        if not isinstance(meta, dict):
            raise DatasetError(self.path, f"{layout.METADATA_NAME} is not a JSON object")
        missing = [k for k in _REQUIRED if k not in meta]
        if missing:
            raise DatasetError(self.path, f"{layout.METADATA_NAME} lacks keys {missing}")
        if meta["format"] != layout.FORMAT_NAME or meta["format_version"] != layout.FORMAT_VERSION:
            raise DatasetError(self.path, f"format {meta['format']!r} v{meta['format_version']} is not "
                                          f"{layout.FORMAT_NAME!r} v{layout.FORMAT_VERSION}")
        return meta

    def _fail(self, message: str):
        raise DatasetError(self.path, message)

    def _check(self) -> None:
        meta = self.metadata
        parsed = layout.parse_archive_name(self.path.name)
        if parsed is not None:
            stem, index = parsed
            if stem != layout.scenario_stem(meta["scenario"]) or index != meta["archive_index"]:
                self._fail(f"file name says scenario {stem!r} archive {index}, metadata says "
                           f"{meta['scenario']!r} archive {meta['archive_index']}")
        episodes, frames = meta["episodes"], meta["frames_per_episode"]
        if not isinstance(episodes, int) or episodes < 1 or not isinstance(frames, int) or frames < 1:
            self._fail(f"metadata episodes={episodes!r} frames_per_episode={frames!r} must be positive ints")
        if meta["total_frames"] != episodes * frames:
            self._fail(f"metadata total_frames={meta['total_frames']} != episodes {episodes} x frames {frames}")
        segments = meta["segments"]
        if len(segments) != episodes:
            self._fail(f"metadata has {len(segments)} segments for {episodes} episodes")
        start = 0
        for j, seg in enumerate(segments):
            if seg.get("episode") != j or seg.get("start") != start or seg.get("end") != start + frames:
                self._fail(f"metadata segment {j} = {seg} is not episode {j}, frames [{start}, {start + frames})")
            start += frames
        fields = meta["fields"]
        missing = [k for k in layout.EPISODE_KEYS if k not in fields]
        if missing:
            self._fail(f"metadata fields lack {missing}")
        self._field_specs = {}
        for key, spec in fields.items():
            try:
                dtype = np.dtype(spec["dtype"])
                shape = tuple(int(s) for s in spec["shape"])
            except (KeyError, TypeError, ValueError) as err:
                self._fail(f"metadata field {key!r} has a bad spec {spec!r}: {err}")
            if not shape or shape[0] != frames:
                self._fail(f"metadata field {key!r} has shape {list(shape)}, expected {frames} frames first")
            if key in layout.EPISODE_SCHEMA and dtype != np.dtype(layout.EPISODE_SCHEMA[key][0]):
                self._fail(f"metadata field {key!r} has dtype {dtype}, the layout says {layout.EPISODE_SCHEMA[key][0]}")
            self._field_specs[key] = (dtype, shape)
            nbytes = dtype.itemsize * int(np.prod(shape))
            for j in range(episodes):
                info = self._member(layout.episode_member(j, key))
                extra = info.file_size - nbytes  # the .npy header: a multiple of 64 bytes
                if not 0 < extra <= _MAX_NPY_HEADER or extra % 64:
                    self._fail(f"member {info.filename} holds {info.file_size} bytes, but its metadata shape "
                               f"{list(shape)} {dtype} needs {nbytes} plus a .npy header")
        self.token_names = sorted(meta["tokens"])
        for name in self.token_names:
            dtype, shape = self._token_spec(name)
            info = self._member(name)
            nbytes = dtype.itemsize * int(np.prod(shape))
            if info.file_size != nbytes:
                self._fail(f"token file {name} holds {info.file_size} bytes, metadata shape {list(shape)} "
                           f"{dtype} needs {nbytes}")
            if info.compress_type != zipfile.ZIP_STORED:
                self._fail(f"token file {name} is compressed; token files must be stored")
        extra_bins = sorted(n for n in self._infos if n.endswith(".bin") and n not in meta["tokens"])
        if extra_bins:
            self._fail(f"members {extra_bins} are not in the metadata's tokens")

    def _member(self, name: str) -> zipfile.ZipInfo:
        info = self._infos.get(name)
        if info is None:
            self._fail(f"missing member {name}")
        return info

    def _token_spec(self, name: str):
        spec = self.metadata["tokens"][name]
        try:
            dtype = np.dtype(spec["dtype"]).newbyteorder("<")
            shape = tuple(int(s) for s in spec["shape"])
        except (KeyError, TypeError, ValueError) as err:
            self._fail(f"metadata tokens[{name!r}] has a bad spec {spec!r}: {err}")
        if spec["dtype"] != layout.TOKEN_DTYPE:
            self._fail(f"token file {name} has dtype {spec['dtype']}, expected {layout.TOKEN_DTYPE}")
        if not shape or shape[0] != self.metadata["total_frames"]:
            self._fail(f"token file {name} has shape {list(shape)}, expected {self.metadata['total_frames']} frames first")
        return dtype, shape

    # -- properties --------------------------------------------------------------------------
    @property
    def scenario(self) -> str:
        return self.metadata["scenario"]

    @property
    def index(self) -> int:
        return self.metadata["archive_index"]

    @property
    def num_episodes(self) -> int:
        return self.metadata["episodes"]

    @property
    def total_frames(self) -> int:
        return self.metadata["total_frames"]

    @property
    def fields(self) -> tuple[str, ...]:
        return tuple(self._field_specs)

    def close(self) -> None:
        self._zip.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __repr__(self) -> str:
        return f"Archive({str(self.path)!r}, scenario={self.scenario!r}, episodes={self.num_episodes})"

    # -- reading -----------------------------------------------------------------------------
    def _data_offset(self, info: zipfile.ZipInfo) -> int:
        if info.filename not in self._offsets:
            try:
                with open(self.path, "rb") as handle:
                    self._offsets[info.filename] = member_data_offset(handle, info)
            except (OSError, zipfile.BadZipFile) as err:
                self._fail(f"member {info.filename}: {err}")
        return self._offsets[info.filename]

    def _map(self, info: zipfile.ZipInfo, offset: int, dtype, shape) -> np.ndarray:
        nbytes = np.dtype(dtype).itemsize * int(np.prod(shape))
        if nbytes == 0:
            return np.zeros(shape, dtype)
        try:
            return np.memmap(self.path, dtype=dtype, mode="r", offset=offset, shape=shape)
        except (OSError, ValueError) as err:
            self._fail(f"member {info.filename}: cannot map {list(shape)} {dtype} at byte {offset}: {err}")

    def read_field(self, episode: int, field: str) -> np.ndarray:
        """One field of one episode; a read-only memory map for stored members."""
        if not 0 <= episode < self.num_episodes:
            raise IndexError(f"{self.path}: episode {episode} out of range [0, {self.num_episodes})")
        if field not in self._field_specs:
            self._fail(f"no field {field!r} (fields: {sorted(self._field_specs)})")
        info = self._member(layout.episode_member(episode, field))
        want_dtype, want_shape = self._field_specs[field]
        try:
            if info.compress_type == zipfile.ZIP_STORED:
                start = self._data_offset(info)
                with open(self.path, "rb") as handle:
                    handle.seek(start)
                    shape, fortran, dtype = _read_npy_header(handle)
                    header_len = handle.tell() - start
                self._check_header(info, shape, fortran, dtype, header_len)
                return self._map(info, start + header_len, dtype, shape)
            with self._zip.open(info) as handle:
                shape, fortran, dtype = _read_npy_header(handle)
                header_len = handle.tell()
                self._check_header(info, shape, fortran, dtype, header_len)
                data = handle.read()
        except DatasetError:
            raise
        except (zipfile.BadZipFile, OSError, EOFError, ValueError) as err:
            self._fail(f"member {info.filename}: {err}")
        if len(data) != want_dtype.itemsize * int(np.prod(want_shape)):
            self._fail(f"member {info.filename}: {len(data)} data bytes for {list(want_shape)} {want_dtype}")
        return np.frombuffer(data, dtype=dtype).reshape(shape).copy()

    def _check_header(self, info, shape, fortran, dtype, header_len) -> None:
        want_dtype, want_shape = self._field_specs[info.filename.split("/", 1)[1][:-4]]
        if tuple(shape) != want_shape or dtype != want_dtype or fortran:
            self._fail(f"member {info.filename} holds {list(shape)} {dtype}{' (Fortran order)' if fortran else ''}, "
                       f"metadata says {list(want_shape)} {want_dtype}")
        nbytes = want_dtype.itemsize * int(np.prod(want_shape))
        if info.file_size != header_len + nbytes:
            self._fail(f"member {info.filename} holds {info.file_size} bytes, its header and shape need "
                       f"{header_len + nbytes}")

    def episode(self, j: int, fields: Iterable[str] | None = None) -> dict:
        """Episode ``j`` of this archive: ``{field: array}`` for ``fields`` (default: the layout's
        EPISODE_KEYS) plus ``scenario``."""
        keys = layout.EPISODE_KEYS if fields is None else tuple(fields)
        out = {key: self.read_field(j, key) for key in keys}
        out["scenario"] = self.scenario
        return out

    def frames(self, field: str) -> np.ndarray:
        """``field`` of every episode in concatenated frame order: shape (N, ...), the order of
        the token files and of ``segment_ids()`` (what a tokenizer reads)."""
        return np.concatenate([self.read_field(j, field) for j in range(self.num_episodes)])

    def tokens(self, name: str) -> np.memmap:
        """A token file as a read-only memory map of shape ``metadata["tokens"][name]["shape"]``."""
        if name not in self.metadata["tokens"]:
            self._fail(f"no token file {name!r} (has: {self.token_names})")
        dtype, shape = self._token_spec(name)
        info = self._member(name)
        return self._map(info, self._data_offset(info), dtype, shape)

    def segment_ids(self) -> np.ndarray:
        """Episode index of every frame in concatenated order (the ``segment_ids.bin`` file if
        present, else derived from the segmentation)."""
        if "segment_ids.bin" in self.metadata["tokens"]:
            return self.tokens("segment_ids.bin")
        frames = self.metadata["frames_per_episode"]
        return np.repeat(np.arange(self.num_episodes, dtype=np.uint32), frames)


class Dataset:
    """All archives under a root, in (scenario, index) order; episodes are numbered through them.

    Attributes:
      root: the folder.
      archives: list of Archive.
      scenarios: sorted scenario names present.
      episodes: list of (scenario, archive path as str, episode index within the archive).
    """

    def __init__(self, root):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(self.root, "dataset root is not a folder")
        found = []
        for entry in self.root.iterdir():
            parsed = layout.parse_archive_name(entry.name)
            if parsed is not None and entry.is_file():
                found.append((parsed, entry))
        self.archives: list[Archive] = [Archive(path) for _, path in sorted(found)]
        self.scenarios: list[str] = sorted({a.scenario for a in self.archives})
        self.episodes: list[tuple[str, str, int]] = [
            (a.scenario, str(a.path), j) for a in self.archives for j in range(a.num_episodes)
        ]
        self._by_path = {str(a.path): a for a in self.archives}
        self._by_name = {a.path.name: a for a in self.archives}

    def __len__(self) -> int:
        return len(self.episodes)

    def __repr__(self) -> str:
        return f"Dataset({str(self.root)!r}, archives={len(self.archives)}, episodes={len(self)})"

    def close(self) -> None:
        for archive in self.archives:
            archive.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def archive(self, key) -> Archive:
        """An archive by Archive, path or file name."""
        if isinstance(key, Archive):
            return key
        text = str(key)
        found = self._by_path.get(text) or self._by_name.get(text) or self._by_name.get(Path(text).name)
        if found is None:
            raise KeyError(f"{self.root}: no archive {text!r}")
        return found

    def archives_of(self, scenario: str) -> list[Archive]:
        if scenario not in self.scenarios:
            raise KeyError(f"{self.root}: no scenario {scenario!r} (has {self.scenarios})")
        return [a for a in self.archives if a.scenario == scenario]

    def episode(self, i: int, fields: Iterable[str] | None = None) -> dict:
        """Episode ``i`` (numbered through all archives): the layout's fields plus ``scenario``."""
        if not -len(self) <= i < len(self):
            raise IndexError(f"{self.root}: episode {i} out of range [0, {len(self)})")
        _, path, j = self.episodes[i]
        return self._by_path[path].episode(j, fields)

    def tokens(self, archive_or_scenario, name: str):
        """Token file ``name`` as a memory map: of one archive (Archive, path or file name), or
        for a scenario name a list of memory maps, one per archive in index order."""
        if isinstance(archive_or_scenario, str) and archive_or_scenario in self.scenarios:
            return [a.tokens(name) for a in self.archives_of(archive_or_scenario)]
        return self.archive(archive_or_scenario).tokens(name)


def open_dataset(root) -> Dataset:
    """Opens every ``<scenario>_<NN>.zip`` under ``root`` (raises DatasetError on a bad one)."""
    return Dataset(root)
