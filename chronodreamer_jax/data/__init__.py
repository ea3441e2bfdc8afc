"""DreamerBench on disk: archive layout, deterministic atomic writer, memory-mapped reader.

See docs/dataset.md for the layout; ``open_dataset(root)`` is the entry point for reading.
"""

from chronodreamer_jax.data.layout import (
    CONTACT_MODES,
    EPISODE_KEYS,
    EPISODE_SCHEMA,
    METADATA_NAME,
    TOKEN_FILES,
    DatasetError,
    archive_name,
    code_version,
    derive_seed,
    parse_archive_name,
    scenario_stem,
)
from chronodreamer_jax.data.reader import Archive, Dataset, open_dataset
from chronodreamer_jax.data.writer import ArchiveWriter, add_token_files, atomic_path, write_archive

__all__ = [
    "CONTACT_MODES", "EPISODE_KEYS", "EPISODE_SCHEMA", "METADATA_NAME", "TOKEN_FILES", "DatasetError",
    "archive_name", "code_version", "derive_seed", "parse_archive_name", "scenario_stem",
    "Archive", "Dataset", "open_dataset", "ArchiveWriter", "add_token_files", "atomic_path", "write_archive",
]
