"""DreamerBench archives: writer -> reader round trip, metadata, token files, errors."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from chronodreamer_jax.data import (
    EPISODE_KEYS,
    DatasetError,
    add_token_files,
    archive_name,
    derive_seed,
    open_dataset,
    parse_archive_name,
    write_archive,
)
from chronodreamer_jax.data import writer as writer_mod
from chronodreamer_jax.data.reader import Archive
from chronodreamer_jax.data.writer import member_data_offset
from tests.test_data_fakes import fake_episode

META = {"scenario": "flashlight-coca", "archive_index": 0, "seeds": [11, 12, 13]}


def _write(tmp_path, compression="deflate", index=0, seeds=(11, 12, 13), scenario="flashlight-coca"):
    episodes = [fake_episode(s, scenario) for s in seeds]
    path = tmp_path / archive_name(scenario, index)
    meta = write_archive(path, episodes, {"scenario": scenario, "archive_index": index, "seeds": list(seeds)},
                         compression=compression)
    return path, episodes, meta


def _rewrite(src, dst, drop=(), replace=None):
    """Copies a zip member by member, dropping some and replacing others' bytes."""
    replace = replace or {}
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            if info.filename in drop:
                continue
            zout.writestr(info, replace.get(info.filename, zin.read(info.filename)))


def test_archive_names():
    assert archive_name("flashlight-box", 3) == "flashlight_box_03.zip"
    assert archive_name("fea-flashlight", 123) == "fea_flashlight_123.zip"
    assert parse_archive_name("waterbottle_coca_07.zip") == ("waterbottle_coca", 7)
    assert parse_archive_name(".flashlight_box_00.zip.123.tmp") is None
    assert parse_archive_name("flashlight_box_0.zip") is None


def test_derive_seed_is_stable_and_distinct():
    # Pinned: SHA-256 based, so the same on every machine and Python process.
    assert derive_seed(0, "flashlight-box", 0) == 15908368
    seeds = {derive_seed(s, sc, e) for s in (0, 1) for sc in ("flashlight-box", "flashlight-coca") for e in range(50)}
    assert len(seeds) == 200
    assert all(0 <= s < 2**31 for s in seeds)
    assert derive_seed(0, "flashlight-box", 0, redraw=1) != derive_seed(0, "flashlight-box", 0)


@pytest.mark.parametrize("compression", ["stored", "deflate"])
def test_round_trip(tmp_path, compression):
    path, episodes, _ = _write(tmp_path, compression)
    _write(tmp_path, compression, index=0, seeds=(5,), scenario="flashlight-box")
    ds = open_dataset(tmp_path)
    assert ds.scenarios == ["flashlight-box", "flashlight-coca"]
    assert len(ds) == 4
    assert ds.episodes[0] == ("flashlight-box", str(tmp_path / "flashlight_box_00.zip"), 0)
    assert ds.episodes[1:] == [("flashlight-coca", str(path), j) for j in range(3)]
    for j, want in enumerate(episodes):
        got = ds.episode(1 + j)
        assert set(got) == set(EPISODE_KEYS) | {"scenario"}
        assert got["scenario"] == "flashlight-coca"
        for key in EPISODE_KEYS:
            assert got[key].dtype == want[key].dtype, key
            np.testing.assert_array_equal(got[key], want[key], err_msg=key)
            if compression == "stored":
                assert isinstance(got[key], np.memmap), key
    # Plain zip tools agree: every CRC holds.
    with zipfile.ZipFile(path) as zf:
        assert zf.testzip() is None
        names = zf.namelist()
    assert names[-1] == "metadata.json"
    assert names[:-1] == sorted(names[:-1])
    ds.close()


def test_stored_members_are_aligned_for_memmap(tmp_path):
    path, _, _ = _write(tmp_path, "stored")
    with zipfile.ZipFile(path) as zf, open(path, "rb") as handle:
        for info in zf.infolist():
            assert info.compress_type == zipfile.ZIP_STORED
            assert member_data_offset(handle, info) % 64 == 0, info.filename
    arr = Archive(path).read_field(0, "q")
    assert arr.ctypes.data % 16 == 0  # .npy headers keep the data 64-byte aligned after the offset


def test_metadata_content(tmp_path):
    path, episodes, meta = _write(tmp_path, "deflate")
    with zipfile.ZipFile(path) as zf:
        stored = json.loads(zf.read("metadata.json"))
    assert stored == meta
    assert meta["scenario"] == "flashlight-coca" and meta["archive_index"] == 0
    assert meta["episodes"] == 3 and meta["frames_per_episode"] == 6 and meta["total_frames"] == 18
    assert meta["resolution"] == [8, 8]
    assert meta["segments"] == [{"episode": j, "start": 6 * j, "end": 6 * j + 6, "seed": 11 + j} for j in range(3)]
    assert sorted(meta["fields"]) == sorted(EPISODE_KEYS)
    for key in EPISODE_KEYS:
        assert meta["fields"][key] == {"dtype": str(episodes[0][key].dtype), "shape": list(episodes[0][key].shape)}
    assert meta["camera_intrinsics"]["ego"] == [40.0, 40.0, 4.0, 4.0]
    assert meta["camera_intrinsics"]["constant"] is True
    assert meta["tokens"] == {} and meta["compression"] == "deflate"


def test_writer_rejects_bad_episodes_and_leaves_no_file(tmp_path):
    good = fake_episode(1)
    cases = {
        "missing": ({k: v for k, v in good.items() if k != "friction"}, "missing episode fields"),
        "rank": (dict(good, q=good["q"][:, :, None]), "'q' has shape"),
        "fixed dim": (dict(good, action=good["action"][:, :2]), "'action' has shape"),
        "named dim": (dict(good, contact_valid=good["contact_valid"][:, :3]), "C=3"),
        "frames": (dict(good, qdot=good["qdot"][:4]), "4 frames"),
        "dtype": (dict(good, contact_bodies=good["contact_bodies"] + 0.5), "dtype float"),
    }
    for name, (episode, message) in cases.items():
        path = tmp_path / f"flashlight_box_{name.replace(' ', '')}.zip"
        with pytest.raises(ValueError, match=message):
            write_archive(path, [episode], {"scenario": "flashlight-box", "archive_index": 0, "seeds": [1]})
        assert list(tmp_path.iterdir()) == [], name
    # Floats are cast to float32; integers that fit are cast too.
    cast = dict(good, q=good["q"].astype(np.float64), contact_mode=good["contact_mode"].astype(np.int64))
    path = tmp_path / "flashlight_box_00.zip"
    write_archive(path, [cast], {"scenario": "flashlight-box", "archive_index": 0, "seeds": [1]})
    got = Archive(path).episode(0)
    assert got["q"].dtype == np.float32 and got["contact_mode"].dtype == np.int8
    np.testing.assert_array_equal(got["contact_mode"], good["contact_mode"])


def test_token_files_add_replace_and_memmap(tmp_path):
    path, episodes, _ = _write(tmp_path, "deflate")
    with zipfile.ZipFile(path) as zf:
        before = {i.filename: zf.read(i.filename) for i in zf.infolist() if i.filename.startswith("ep")}
    video = np.arange(18 * 4, dtype=np.int64).reshape(18, 4) * 1000
    segments = np.repeat(np.arange(3), 6)
    meta = add_token_files(path, {"video.bin": video, "segment_ids.bin": segments},
                           {"token_grid": [2, 2], "codebook_size": 65536, "sim": {"note": "kept"}})
    assert meta["tokens"]["video.bin"] == {"dtype": "uint32", "shape": [18, 4]}
    assert meta["token_grid"] == [2, 2] and meta["episodes"] == 3
    splat = np.full((18, 4), 7, dtype=np.uint32)
    add_token_files(path, {"contact_splat.bin": splat})
    archive = Archive(path)
    assert archive.token_names == ["contact_splat.bin", "segment_ids.bin", "video.bin"]
    mapped = archive.tokens("video.bin")
    assert isinstance(mapped, np.memmap) and mapped.dtype == np.uint32 and not mapped.flags.writeable
    np.testing.assert_array_equal(mapped, video)
    np.testing.assert_array_equal(archive.tokens("contact_splat.bin"), splat)
    np.testing.assert_array_equal(archive.segment_ids(), segments)
    rgb = archive.frames("rgb_ego")
    assert rgb.shape == (18, 8, 8, 3)
    for j in range(3):  # frames of episode j sit where segment_ids says
        np.testing.assert_array_equal(rgb[archive.segment_ids() == j], episodes[j]["rgb_ego"])
    assert archive.metadata["codebook_size"] == 65536
    ds = open_dataset(tmp_path)
    np.testing.assert_array_equal(ds.tokens("flashlight-coca", "video.bin")[0], video)
    np.testing.assert_array_equal(ds.tokens(path.name, "video.bin"), video)
    # Replacing one token file keeps the others and every episode member byte for byte.
    add_token_files(path, {"video.bin": video + 1})
    with zipfile.ZipFile(path) as zf:
        assert zf.testzip() is None
        names = zf.namelist()
        after = {n: zf.read(n) for n in names if n.startswith("ep")}
    assert names[-4:] == ["contact_splat.bin", "segment_ids.bin", "video.bin", "metadata.json"]
    assert len(names) == len(set(names))
    assert after == before
    archive = Archive(path)
    np.testing.assert_array_equal(archive.tokens("video.bin"), video + 1)
    np.testing.assert_array_equal(archive.tokens("contact_splat.bin"), splat)
    for key in EPISODE_KEYS:
        np.testing.assert_array_equal(archive.read_field(2, key), episodes[2][key])


def test_token_files_errors_and_atomicity(tmp_path, monkeypatch):
    path, _, _ = _write(tmp_path, "stored")
    original = path.read_bytes()
    with pytest.raises(ValueError, match="leading axis"):
        add_token_files(path, {"video.bin": np.zeros((17, 4), np.uint32)})
    with pytest.raises(ValueError, match="outside uint32"):
        add_token_files(path, {"video.bin": np.full((18, 4), -1)})
    with pytest.raises(ValueError, match="integers"):
        add_token_files(path, {"video.bin": np.zeros((18, 4), np.float32)})
    with pytest.raises(ValueError, match="token file name"):
        add_token_files(path, {"video.npy": np.zeros((18, 4), np.uint32)})
    assert path.read_bytes() == original

    real = writer_mod.write_member

    def crash(zf, name, *args, **kwargs):
        if name == "metadata.json":
            raise OSError("disk full (simulated)")
        return real(zf, name, *args, **kwargs)

    monkeypatch.setattr(writer_mod, "write_member", crash)
    with pytest.raises(OSError, match="simulated"):
        add_token_files(path, {"video.bin": np.zeros((18, 4), np.uint32)})
    assert path.read_bytes() == original
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


def test_reader_errors_name_the_file(tmp_path):
    path, _, meta = _write(tmp_path, "stored")
    # Corrupt zip.
    bad = tmp_path / "flashlight_box_00.zip"
    bad.write_bytes(b"this is not a zip file" * 10)
    with pytest.raises(DatasetError, match=r"flashlight_box_00\.zip: not a readable zip"):
        open_dataset(tmp_path)
    bad.unlink()
    # Truncated archive.
    cut = tmp_path / "flashlight_box_01.zip"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(DatasetError, match=r"flashlight_box_01\.zip: not a readable zip"):
        Archive(cut)
    cut.unlink()
    # Missing member.
    missing = tmp_path / "flashlight_coca_02.zip"
    _rewrite(path, missing, drop={"ep0001/qdot.npy"},
             replace={"metadata.json": json.dumps(dict(meta, archive_index=2)).encode()})
    with pytest.raises(DatasetError, match=r"flashlight_coca_02\.zip: missing member ep0001/qdot\.npy"):
        Archive(missing)
    missing.unlink()
    # Metadata shape disagreeing with the member sizes.
    wrong = dict(meta, fields=dict(meta["fields"], q={"dtype": "float32", "shape": [6, 5]}))
    _rewrite(path, missing, replace={"metadata.json": json.dumps(dict(wrong, archive_index=2)).encode()})
    with pytest.raises(DatasetError, match=r"flashlight_coca_02\.zip: member ep0000/q\.npy holds"):
        Archive(missing)
    # Same byte count, other shape: caught when the .npy header is read.
    wrong = dict(meta, fields=dict(meta["fields"], q={"dtype": "float32", "shape": [6, 2, 2]}))
    _rewrite(path, missing, replace={"metadata.json": json.dumps(dict(wrong, archive_index=2)).encode()})
    with pytest.raises(DatasetError, match=r"ep0000/q\.npy holds \[6, 4\] float32, metadata says \[6, 2, 2\]"):
        Archive(missing).read_field(0, "q")
    # File name disagreeing with the metadata.
    _rewrite(path, missing)
    with pytest.raises(DatasetError, match="metadata says 'flashlight-coca' archive 0"):
        Archive(missing)
    # Token file size disagreeing with its metadata.
    add_token_files(path, {"video.bin": np.zeros((18, 4), np.uint32)})
    with zipfile.ZipFile(path) as zf:
        meta2 = json.loads(zf.read("metadata.json"))
    meta2["tokens"]["video.bin"]["shape"] = [18, 5]
    _rewrite(path, missing, replace={"metadata.json": json.dumps(dict(meta2, archive_index=2)).encode()})
    with pytest.raises(DatasetError, match="token file video.bin holds 288 bytes"):
        Archive(missing)


def test_optional_extra_fields_are_kept(tmp_path):
    episodes = [dict(fake_episode(s), reward=np.arange(6, dtype=np.float32) * s) for s in (1, 2)]
    path = tmp_path / "flashlight_box_00.zip"
    meta = write_archive(path, episodes, {"scenario": "flashlight-box", "archive_index": 0, "seeds": [1, 2]})
    assert meta["fields"]["reward"] == {"dtype": "float32", "shape": [6]}
    archive = Archive(path)
    assert set(archive.episode(1)) == set(EPISODE_KEYS) | {"scenario"}  # the layout's keys by default
    np.testing.assert_array_equal(archive.episode(1, fields=["reward"])["reward"], episodes[1]["reward"])
    with pytest.raises(ValueError, match=r"fields \['reward'\] differ from episode 0"):
        write_archive(tmp_path / "flashlight_box_01.zip", [episodes[0], fake_episode(3)],
                      {"scenario": "flashlight-box", "archive_index": 1, "seeds": [1, 3]})
    with pytest.raises(ValueError, match="extra field 'reward' must be a numeric array with 6 frames"):
        write_archive(tmp_path / "flashlight_box_01.zip", [dict(fake_episode(3), reward=np.zeros(5))],
                      {"scenario": "flashlight-box", "archive_index": 1, "seeds": [3]})
    assert not (tmp_path / "flashlight_box_01.zip").exists()


def test_atomic_path_replaces_on_success_and_keeps_the_old_file_on_failure(tmp_path):
    target = tmp_path / "meta.json"
    target.write_text("old")
    with writer_mod.atomic_path(target) as tmp:
        assert tmp.parent == tmp_path and tmp.name.startswith(".") and target.read_text() == "old"
        tmp.write_text("new")
    assert target.read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["meta.json"]
    with pytest.raises(RuntimeError, match="disk full"):
        with writer_mod.atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("disk full")
    assert target.read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["meta.json"]


def test_remove_stale_temps_removes_only_dead_writers_temporaries(tmp_path):
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()  # its pid now names no process (a reuse within the test is vanishingly unlikely)
    dead = tmp_path / f".flashlight_box_00.zip.{gone.pid}.tmp"
    mine = writer_mod.temp_path_for(tmp_path / "flashlight_box_01.zip")
    others = [tmp_path / "flashlight_box_02.zip", tmp_path / ".notes.tmp", tmp_path / f".x.zip.{gone.pid}.bak"]
    for path in [dead, mine, *others]:
        path.write_bytes(b"partial")
    assert mine.name == f".flashlight_box_01.zip.{os.getpid()}.tmp"
    assert writer_mod.remove_stale_temps(tmp_path) == [dead]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in [mine, *others])
    assert writer_mod.remove_stale_temps(tmp_path / "missing") == []


def test_npy_header_is_numpys_and_to_json_makes_plain_values():
    array = np.arange(12, dtype=np.int16).reshape(3, 4)
    stream = io.BytesIO()
    np.save(stream, array)
    assert stream.getvalue().startswith(writer_mod.npy_header(array))
    assert len(writer_mod.npy_header(array)) % 64 == 0  # numpy pads headers for aligned data
    value = {"a": np.float32(0.5), 3: (np.int64(2), Path("x/y")), "arr": np.ones((2,), np.int8), "bad": float("nan")}
    assert writer_mod.to_json(value) == {"a": 0.5, "3": [2, "x/y"], "arr": [1, 1], "bad": "nan"}
    assert json.loads(writer_mod.dump_json(value)) == writer_mod.to_json(value)
