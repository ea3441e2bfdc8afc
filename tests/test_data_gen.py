"""``python -m data_gen`` and ``python -m data_gen.validate`` with a fake simulator (no MJX)."""

from __future__ import annotations

import dataclasses
import json
import pathlib
import subprocess
import signal
import sys
import time
import zipfile

import numpy as np
import pytest

import data_gen.__main__ as cli
from chronodreamer_jax.data import EPISODE_KEYS, DatasetError, archive_name, derive_seed, open_dataset
from chronodreamer_jax.data import writer as writer_mod
from data_gen import generate as gen
from data_gen import validate
from tests.test_data_fakes import SCENARIOS, FakeBackend, fake_episode

# 3 episodes per scenario in archives of 2 -> archives _00 (2 episodes) and _01 (1) per scenario;
# 6-frame episodes (the demo config's 300 would only slow the fake simulator down).
SMALL = ["episodes_per_scenario=3", "episodes_per_archive=2", "batch_size=1", "sim.frames_per_episode=6"]


def _config(*overrides, backend=None):
    return gen.load_config("demo", [*SMALL, *overrides], backend or FakeBackend())


def _run(out, *overrides, backend=None, scenarios=None):
    backend = backend or FakeBackend()
    config = _config(*overrides, backend=backend)
    return gen.generate(config, out, scenarios, backend, progress=False, log=lambda _: None), backend


def test_config_expands_sim_section_and_rejects_unknown_keys():
    config = _config("sim.frames_per_episode=4", "sim.splat.m_max=5.0", "seed=3")
    assert config["sim"]["frames_per_episode"] == 4 and config["seed"] == 3
    cfg = gen.build_sim_config(config, FakeBackend())
    assert cfg.frames_per_episode == 4 and cfg.splat.m_max == 5.0 and cfg.batch_size == 1
    assert cfg.friction_range == (0.3, 1.0)  # tuples stay tuples
    assert gen.build_sim_config(_config("sim_preset='paper'"), FakeBackend()).image_size == 16
    for bad, message in [("nonexistent=1", "unknown config key 'nonexistent'"),
                         ("sim.nonexistent=1", "unknown config key 'sim.nonexistent'"),
                         ("episodes_per_archive=two", "expected an int"),
                         ("episodes_per_archive=0", "episodes_per_archive must be an int >= 1"),
                         ("compression='lzma'", "compression must be")]:
        with pytest.raises(ValueError, match=message):
            _config(bad)


def test_cli_set_unknown_key_is_an_error(tmp_path, capsys):
    out = tmp_path / "data"
    assert cli.main(["--out", str(out), "--set", "sim.frames_per_episod=4"], backend=FakeBackend()) == 2
    assert "unknown config key 'sim.frames_per_episod'" in capsys.readouterr().err
    assert cli.main(["--out", str(out), "--scenarios", "flashlight-box,nope"], backend=FakeBackend()) == 2
    assert "unknown scenarios ['nope']" in capsys.readouterr().err
    assert not out.exists()


def test_cli_generates_validates_and_prints_summary(tmp_path, capsys):
    out = tmp_path / "data"
    backend = FakeBackend()
    argv = ["--out", str(out), "--scenarios", "flashlight-box,fea-flashlight", *sum((["--set", s] for s in SMALL), [])]
    assert cli.main(argv, backend=backend) == 0
    captured = capsys.readouterr()
    assert sorted(p.name for p in out.iterdir()) == [
        "fea_flashlight_00.zip", "fea_flashlight_01.zip", "flashlight_box_00.zip", "flashlight_box_01.zip"]
    assert "OK: every archive agrees" in captured.out
    # The progress bar (stderr) shows episodes, frames/s and the ETA.
    assert "episodes 6/6" in captured.err and "frame/s" in captured.err and "<" in captured.err
    row = next(line for line in captured.out.splitlines() if line.startswith("flashlight-box"))
    ds = open_dataset(out)
    eps = [ds.episode(i) for i, e in enumerate(ds.episodes) if e[0] == "flashlight-box"]
    collision = np.concatenate([e["collision"] for e in eps]).mean()
    valid = np.concatenate([e["contact_valid"] for e in eps])
    mags = np.linalg.norm(np.concatenate([e["contact_force"] for e in eps]), axis=-1)[valid]
    assert row.split()[1:5] == ["2", "3", "18", f"{collision:.1%}"]
    assert float(row.split()[5]) == pytest.approx(valid.sum() / 18, abs=0.005)
    assert float(row.split()[6]) == pytest.approx(mags.mean(), abs=5e-4)
    assert float(row.split()[7]) == pytest.approx(np.percentile(mags, 95), abs=5e-4)
    # Running it again resumes with nothing missing.
    assert cli.main(argv, backend=backend) == 0
    assert "nothing to do: all 4 archives are complete" in capsys.readouterr().out
    assert len(backend.calls) == 6


def test_generated_archives_hold_the_episodes_and_metadata(tmp_path):
    out = tmp_path / "data"
    result, backend = _run(out, "seed=7")
    assert len(result["written"]) == 8 and result["frames"] == 4 * 3 * 6
    ds = open_dataset(out)
    assert ds.scenarios == sorted(SCENARIOS) and len(ds) == 12
    archive = ds.archive("waterbottle_coca_00.zip")
    meta = archive.metadata
    requested = [derive_seed(7, "waterbottle-coca", e) for e in (0, 1)]
    used = [s + 1 if s % 5 == 0 else s for s in requested]
    assert meta["requested_seeds"] == requested and meta["seeds"] == used
    assert [seg["seed"] for seg in meta["segments"]] == used
    assert meta["diverged_redraws"] == sum(s % 5 == 0 for s in requested)
    assert meta["diverged_seeds"] == [s for s in requested if s % 5 == 0]
    assert meta["generation"]["scenario_episodes"] == [0, 1]
    assert meta["frame_rate"] == 20.0 and meta["substeps_per_frame"] == 25 and meta["max_contacts"] == 5
    assert meta["splat"] == {"height": 8, "width": 8, "m_max": 20.0}
    assert meta["sim"]["batch_size"] == 1 and meta["sim_info"] == {"frame_rate": 20.0, "solver": "Newton"}
    assert meta["code_version"]["package"] == "0.1.0"
    assert ds.archive("waterbottle_coca_01.zip").metadata["generation"]["scenario_episodes"] == [2]
    got = archive.episode(1)
    want = fake_episode(used[1], "waterbottle-coca")
    for key in EPISODE_KEYS:
        np.testing.assert_array_equal(got[key], want[key])
    assert validate.validate_dataset(out).ok


def test_same_seed_gives_byte_identical_archives(tmp_path):
    _run(tmp_path / "a")
    _run(tmp_path / "b")
    _run(tmp_path / "c", "seed=1")
    names = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert names == sorted(p.name for p in (tmp_path / "b").iterdir())
    for name in names:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
        assert (tmp_path / "a" / name).read_bytes() != (tmp_path / "c" / name).read_bytes(), name


def test_interrupted_run_leaves_no_partial_archive_and_resumes(tmp_path):
    out = tmp_path / "data"
    # Calls (batch_size=1): flashlight-box 00 needs 2 calls, _01 one; crash in the 4th call
    # (flashlight-coca_00, second episode) after its first episode has been written.
    with pytest.raises(RuntimeError, match="simulated crash"):
        _run(out, backend=FakeBackend(fail_on_call=3))
    assert sorted(p.name for p in out.iterdir()) == ["flashlight_box_00.zip", "flashlight_box_01.zip"]
    kept = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in out.iterdir()}
    assert validate.validate_dataset(out, scenarios=["flashlight-box"]).ok
    report = validate.validate_dataset(out)
    assert report.ok  # only complete archives exist ...
    result, backend = _run(out)  # ... and the re-run makes only the missing ones
    assert sorted(p.name for p in result["skipped"]) == sorted(kept)
    assert {call[0] for call in backend.calls} == set(SCENARIOS) - {"flashlight-box"}
    assert len(backend.calls) == 3 * 3
    for name, (data, mtime) in kept.items():
        assert (out / name).read_bytes() == data and (out / name).stat().st_mtime_ns == mtime
    # The resumed dataset equals one generated in a single run.
    _run(tmp_path / "fresh")
    for path in out.iterdir():
        assert path.read_bytes() == (tmp_path / "fresh" / path.name).read_bytes()
    # A third run has nothing to do.
    result, backend = _run(out)
    assert result["written"] == [] and backend.calls == []


def test_crash_inside_the_writer_leaves_previous_archive_intact(tmp_path, monkeypatch):
    out = tmp_path / "data"
    _run(out, scenarios=["flashlight-box"])
    target = out / "flashlight_box_01.zip"
    before = target.read_bytes()
    target.unlink()
    real, count = writer_mod.write_array, {"n": 0}

    def crash(*args, **kwargs):
        count["n"] += 1
        if count["n"] == 5:
            raise KeyboardInterrupt  # like Ctrl-C in the middle of an archive
        return real(*args, **kwargs)

    monkeypatch.setattr(writer_mod, "write_array", crash)
    with pytest.raises(KeyboardInterrupt):
        _run(out, scenarios=["flashlight-box"])
    assert sorted(p.name for p in out.iterdir()) == ["flashlight_box_00.zip"]
    monkeypatch.setattr(writer_mod, "write_array", real)
    _run(out, scenarios=["flashlight-box"])
    assert target.read_bytes() == before


def test_stale_temp_files_are_removed_and_other_configs_refused(tmp_path):
    out = tmp_path / "data"
    out.mkdir()
    stale = out / ".flashlight_box_00.zip.999999999.tmp"
    stale.write_bytes(b"half an archive")
    _run(out, scenarios=["flashlight-box"])
    assert not stale.exists()
    with pytest.raises(DatasetError, match=r"flashlight_box_00\.zip: existing archive was generated with another"):
        _run(out, "seed=5", scenarios=["flashlight-box"])
    (out / "flashlight_box_00.zip").write_bytes(b"garbage")
    with pytest.raises(DatasetError, match=r"flashlight_box_00\.zip: existing archive is unreadable"):
        _run(out, scenarios=["flashlight-box"])


def _validate_main(root, capsys):
    code = validate.main([str(root)])
    return code, capsys.readouterr().out


def test_validator_catches_truncation_corruption_and_mismatch(tmp_path, capsys):
    out = tmp_path / "data"
    _run(out, scenarios=["flashlight-box", "flashlight-coca"])
    code, text = _validate_main(out, capsys)
    assert code == 0 and "OK" in text
    names = ["flashlight_box_00.zip", "flashlight_box_01.zip", "flashlight_coca_00.zip", "flashlight_coca_01.zip"]
    originals = {n: (out / n).read_bytes() for n in names}

    def check(name, expected):
        code, text = _validate_main(out, capsys)
        assert code == 1, text
        problems = text.split("PROBLEMS", 1)[1]
        assert name in problems and expected in problems, problems
        (out / name).write_bytes(originals[name])

    # Truncated archive (an interrupted copy).
    (out / names[0]).write_bytes(originals[names[0]][:-200])
    check(names[0], "not a readable zip")
    # Corrupt zip: garbage.
    (out / names[1]).write_bytes(b"\0" * 1000)
    check(names[1], "not a readable zip")
    # Flipped bytes inside a deflated member: the CRC pass catches it.
    data = bytearray(originals[names[2]])
    with zipfile.ZipFile(out / names[2]) as zf:
        info = zf.getinfo("ep0001/rgb_ego.npy")
    data[info.header_offset + 200] ^= 0xFF
    (out / names[2]).write_bytes(bytes(data))
    code, text = _validate_main(out, capsys)
    assert code == 1 and names[2] in text
    (out / names[2]).write_bytes(originals[names[2]])

    # Metadata disagreeing with the arrays: rewrite the zip with an edited metadata.json.
    def with_metadata(name, edit):
        with zipfile.ZipFile(out / name) as zf:
            members = [(i, zf.read(i.filename)) for i in zf.infolist()]
        meta = json.loads(members[-1][1])
        edit(meta)
        with zipfile.ZipFile(out / name, "w") as zf:
            for info, blob in members[:-1]:
                zf.writestr(info, blob)
            zf.writestr(members[-1][0], json.dumps(meta))

    with_metadata(names[3], lambda m: m.update(frames_per_episode=5, total_frames=5))
    check(names[3], "is not episode 0, frames [0, 5)")
    with_metadata(names[3], lambda m: m["fields"]["contact_force"].update(dtype="float16"))
    check(names[3], "contact_force")
    with_metadata(names[2], lambda m: m["fields"].pop("friction"))
    check(names[2], "fields lack ['friction']")
    # A missing archive of a scenario makes the dataset incomplete.
    (out / names[1]).unlink()
    check(names[1], "incomplete")


def test_validator_catches_non_finite_forces_and_bad_modes(tmp_path, capsys):
    out = tmp_path / "data"
    ep = fake_episode(1)
    ep["contact_force"][2, 0, 1] = np.nan
    ep["contact_mode"][3] = np.where(ep["contact_valid"][3], 0, 2)
    ep["collision"][:] = False
    writer_mod.write_archive(out / archive_name("flashlight-box", 0), [ep],
                             {"scenario": "flashlight-box", "archive_index": 0, "seeds": [1]})
    code, text = _validate_main(out, capsys)
    assert code == 1
    assert "note: flashlight-box: collision in 0.0% of frames, outside the 20%-70% target" in text
    assert "field contact_force has 1 non-finite values" in text
    assert "contact slots have mode 0" in text


def test_validator_in_parallel_agrees_with_one_process(tmp_path):
    out = tmp_path / "data"
    _run(out, scenarios=["flashlight-box", "flashlight-coca"])
    (out / "flashlight_coca_01.zip").write_bytes(b"broken")
    one, two = (validate.validate_dataset(out, jobs=j) for j in (1, 2))
    assert not one.ok and one.problems == two.problems and len(one.problems) == 1
    assert sorted(one.stats) == sorted(two.stats) == ["flashlight-box", "flashlight-coca"]
    for name in one.stats:
        a, b = one.stats[name], two.stats[name]
        assert (a.archives, a.episodes, a.frames, a.collision_frames, a.valid_contacts, a.indices) == \
               (b.archives, b.episodes, b.frames, b.collision_frames, b.valid_contacts, b.indices)
        assert a.force_stats() == b.force_stats()
    assert one.stats["flashlight-box"].episodes == 3 and one.stats["flashlight-coca"].episodes == 2


def test_validator_interrupted_prints_the_archives_it_finished(tmp_path, capsys, monkeypatch):
    out = tmp_path / "data"
    _run(out, scenarios=["flashlight-box"])
    real, calls = validate.check_archive, []

    def interrupted_on_second(path, *args):
        calls.append(path)
        if len(calls) == 2:
            raise KeyboardInterrupt  # what SIGTERM becomes in main()
        return real(path, *args)

    monkeypatch.setattr(validate, "check_archive", interrupted_on_second)
    code = validate.main([str(out), "--jobs", "1"])
    text = capsys.readouterr().out
    assert code == 2, text
    assert "PARTIAL: interrupted after 1 of 2 archives" in text and "INCOMPLETE: 1 archives not checked" in text
    row = next(line for line in text.splitlines() if line.startswith("flashlight-box"))
    assert row.split()[1:4] == ["1", "2", str(2 * fake_episode(0)["collision"].shape[0])]
    assert "lacks archives" not in text and "OK" not in text
    with pytest.raises(SystemExit):
        validate.main([str(out), "--jobs", "0"])


def test_cli_reports_invalid_sim_config(tmp_path, capsys):
    class Strict(FakeBackend):
        @dataclasses.dataclass(frozen=True)
        class SimConfig(FakeBackend.SimConfig):
            def __post_init__(self):
                if self.frames_per_episode > 100:
                    raise ValueError("invalid SimConfig: frames_per_episode too large")

            @classmethod
            def demo(cls):
                return cls()

    assert cli.main(["--out", str(tmp_path / "d"), "--set", "sim.frames_per_episode=101"], backend=Strict()) == 2
    assert "frames_per_episode too large" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_validate_module_entry_point(tmp_path):
    _run(tmp_path / "data", scenarios=["flashlight-box"])
    repo = pathlib.Path(__file__).resolve().parents[1]
    done = subprocess.run([sys.executable, "-m", "data_gen.validate", str(tmp_path / "data"), "--no-crc"],
                          cwd=repo, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "flashlight-box" in done.stdout and "OK" in done.stdout
    (tmp_path / "data" / "flashlight_box_01.zip").write_bytes(b"broken")
    done = subprocess.run([sys.executable, "-m", "data_gen.validate", str(tmp_path / "data")],
                          cwd=repo, capture_output=True, text=True, timeout=120)
    assert done.returncode == 1 and "flashlight_box_01.zip: not a readable zip" in done.stdout


@pytest.mark.parametrize("signame", ["SIGTERM", "SIGKILL"])
def test_killed_process_leaves_complete_archives_only(tmp_path, signame):
    out, marker = tmp_path / "data", tmp_path / "stalled"
    repo = pathlib.Path(__file__).resolve().parents[1]
    sets = " ".join(f"'--set', '{s}'," for s in SMALL)
    code = (f"import data_gen.__main__ as c; from tests.test_data_fakes import SlowBackend; "
            f"c.main(['--out', {str(out)!r}, '--scenarios', 'flashlight-box', '--no-progress', {sets}], "
            f"backend=SlowBackend({str(marker)!r}, stall_on_call=2))")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=repo)
    try:
        deadline = time.monotonic() + 60
        done = out / "flashlight_box_00.zip"
        while not (marker.exists() and done.exists()):  # stalled in archive _01, _00 written
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        assert [p.name for p in out.iterdir() if not p.name.startswith(".")] == ["flashlight_box_00.zip"]
        proc.send_signal(getattr(signal, signame))
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    names = sorted(p.name for p in out.iterdir())
    temps = [n for n in names if n.endswith(".tmp")]
    assert [n for n in names if not n.endswith(".tmp")] == ["flashlight_box_00.zip"]
    assert temps == ([] if signame == "SIGTERM" else [f".flashlight_box_01.zip.{proc.pid}.tmp"])
    result, backend = _run(out, scenarios=["flashlight-box"])  # resume: cleans up, makes _01 only
    assert [p.name for p in result["written"]] == ["flashlight_box_01.zip"]
    assert sorted(p.name for p in out.iterdir()) == ["flashlight_box_00.zip", "flashlight_box_01.zip"]
    assert validate.validate_dataset(out).ok


def test_writing_overlaps_the_next_simulation(tmp_path, monkeypatch):
    events = []

    class Logged(FakeBackend):
        def record_episodes(self, scenario, cfg, seeds, progress=None):
            events.append(("sim", len(self.calls)))
            return super().record_episodes(scenario, cfg, seeds, progress)

    real = writer_mod.ArchiveWriter.add_episode

    def slow_add(self, episode):
        time.sleep(0.3)
        index = real(self, episode)
        events.append(("written", self.path.name, index))
        return index

    monkeypatch.setattr(writer_mod.ArchiveWriter, "add_episode", slow_add)
    _run(tmp_path / "data", backend=Logged(), scenarios=["flashlight-box"])
    # The second simulation starts while the first episode is still being written.
    assert events.index(("sim", 1)) < events.index(("written", "flashlight_box_00.zip", 0))
    assert validate.validate_dataset(tmp_path / "data").ok


# ---------------------------------------------------------------------------------------------
# record_episodes calls spanning archives.


class ChainBackend(FakeBackend):
    """Re-draws as the real record_episodes does: rounds of up to ``cfg.batch_size`` pending
    episodes, a diverged one (here: the seed is divisible by 3) re-queued with
    ``derived_seed(requested, attempt)``, so that an episode may diverge several times."""

    @staticmethod
    def derived_seed(seed, attempt):
        return (seed * 1_000_003 + attempt * 7_919) % 2**31

    def record_episodes(self, scenario, cfg, seeds, progress=None):
        self.calls.append((scenario, tuple(seeds)))
        used, attempts, diverged, episodes = list(seeds), [0] * len(seeds), [], [None] * len(seeds)
        diverged_episodes = []
        pending = list(range(len(seeds)))
        while pending:
            batch, pending = pending[:cfg.batch_size], pending[cfg.batch_size:]
            for i in batch:
                progress(cfg.frames_per_episode)
                if used[i] % 3 == 0:
                    diverged.append(used[i])
                    diverged_episodes.append([i, attempts[i]])
                    attempts[i] += 1
                    used[i] = self.derived_seed(seeds[i], attempts[i])
                    pending.append(i)
                else:
                    episodes[i] = fake_episode(used[i], scenario, cfg.frames_per_episode, cfg.image_size,
                                               cfg.max_contacts)
        return episodes, {"seeds": used, "requested_seeds": list(seeds), "diverged_redraws": len(diverged),
                          "diverged_seeds": diverged, "diverged_episodes": diverged_episodes,
                          "frame_rate": cfg.frame_rate, "solver": cfg.solver}


def _per_archive_calls(todo, batch_size):
    """The packing before calls could span archives: each archive alone, batch_size per call."""
    return [[(plan, pos) for pos in range(lo, min(lo + batch_size, len(plan.seeds)))]
            for plan in todo for lo in range(0, len(plan.seeds), batch_size)]


def _without_batching(meta):
    """An archive's metadata less the entries that describe the batching (and so the fingerprint)."""
    meta = json.loads(json.dumps(meta))
    for entry in ("batch_size", "fingerprint"):
        meta["generation"].pop(entry)
    meta["sim"].pop("batch_size")
    return meta


def test_calls_spanning_archives_give_the_same_archives(tmp_path):
    one, _ = _run(tmp_path / "one", "episodes_per_archive=1", "batch_size=1")
    two, backend = _run(tmp_path / "two", "episodes_per_archive=1", "batch_size=2")
    # 3 archives of 1 episode per scenario -> calls of episodes (0, 1) and (2,), one scenario each.
    assert backend.calls == [(s, tuple(derive_seed(0, s, e) for e in episodes))
                             for s in SCENARIOS for episodes in ((0, 1), (2,))]
    assert [p.name for p in one["written"]] == [p.name for p in two["written"]]
    assert len(two["written"]) == 12 and one["frames"] == two["frames"] == 12 * 6
    a, b = open_dataset(tmp_path / "one"), open_dataset(tmp_path / "two")
    for name in (p.name for p in one["written"]):
        x, y = a.archive(name), b.archive(name)
        assert x.num_episodes == y.num_episodes == 1
        for key in EPISODE_KEYS:
            np.testing.assert_array_equal(x.episode(0)[key], y.episode(0)[key])
        assert _without_batching(x.metadata) == _without_batching(y.metadata), name
        assert y.metadata["generation"]["batch_size"] == 2
    # fea-flashlight's episode 1 (seed divisible by 5) is re-drawn in the call it shares with
    # episode 0: the redraw belongs to archive _01 only.
    s0, s1 = (derive_seed(0, "fea-flashlight", e) for e in (0, 1))
    assert s1 % 5 == 0 and s0 % 5 != 0
    first, second = (b.archive(f"fea_flashlight_0{i}.zip").metadata for i in (0, 1))
    assert (first["seeds"], first["diverged_redraws"], first["diverged_seeds"]) == ([s0], 0, [])
    assert (second["seeds"], second["diverged_redraws"], second["diverged_seeds"]) == ([s1 + 1], 1, [s1])
    assert validate.validate_dataset(tmp_path / "two").ok


def test_redraws_in_calls_spanning_archives_are_kept_with_their_archive(tmp_path, monkeypatch):
    # 7 episodes in archives of 3 (3, 3, 1), calls of 2: calls (0, 1), (2 | 3), (4, 5), (6) per
    # scenario. Reference: the same config simulated one archive at a time (the old packing).
    # With seed 3, an archive's redraws come back from the packed calls in another order than
    # from its own calls, and a call spanning two archives re-draws its second archive's episode.
    sets = ("episodes_per_scenario=7", "episodes_per_archive=3", "batch_size=2", "seed=3")
    _, backend = _run(tmp_path / "packed", *sets, backend=ChainBackend())
    assert [len(seeds) for _, seeds in backend.calls] == [2, 2, 2, 1] * len(SCENARIOS)
    with monkeypatch.context() as patch:
        patch.setattr(gen, "pack_calls", _per_archive_calls)
        _, alone = _run(tmp_path / "alone", *sets, backend=ChainBackend())
    assert [len(seeds) for _, seeds in alone.calls] == [2, 1, 2, 1, 1] * len(SCENARIOS)
    names = sorted(p.name for p in (tmp_path / "alone").iterdir())
    assert names == sorted(p.name for p in (tmp_path / "packed").iterdir()) and len(names) == 12
    for name in names:
        assert (tmp_path / "packed" / name).read_bytes() == (tmp_path / "alone" / name).read_bytes(), name
    # The data has what the test is about: episodes re-drawn (some more than once) in a call
    # holding two archives, recorded in their own archive's metadata.
    ds = open_dataset(tmp_path / "packed")
    chain = ChainBackend.derived_seed
    spanning_redraws = 0
    for scenario in SCENARIOS:
        metas = [ds.archive(archive_name(scenario, i)).metadata for i in range(3)]
        for meta in metas:
            chains = {s: [s, *(chain(s, k) for k in range(1, 8))] for s in meta["requested_seeds"]}
            redrawn = [s for s in meta["requested_seeds"] if s % 3 == 0]
            assert meta["diverged_redraws"] == len(meta["diverged_seeds"]) >= len(redrawn)
            assert all(any(d in c for c in chains.values()) for d in meta["diverged_seeds"])
            assert meta["seeds"] == [next(x for x in chains[s] if x % 3) for s in meta["requested_seeds"]]
        spanning_redraws += metas[1]["requested_seeds"][0] % 3 == 0  # in the call (_00's 2 | _01's 0)
    every = [ds.archive(name).metadata for name in names]
    assert spanning_redraws and any(set(m["diverged_seeds"]) - set(m["requested_seeds"]) for m in every)
    assert validate.validate_dataset(tmp_path / "packed").ok


def test_resume_batches_only_missing_archives_across_gaps(tmp_path, capsys):
    out = tmp_path / "data"
    sets = ("episodes_per_archive=1", "batch_size=2")
    _run(out, *sets)
    kept = {p.name: p.read_bytes() for p in out.iterdir()}
    for name in ("flashlight_box_00.zip", "flashlight_box_02.zip", "fea_flashlight_01.zip"):
        (out / name).unlink()
    result, backend = _run(out, *sets)
    assert sorted(p.name for p in result["written"]) == [
        "fea_flashlight_01.zip", "flashlight_box_00.zip", "flashlight_box_02.zip"]
    # flashlight-box's missing _00 and _02 share one call; fea-flashlight gets its own.
    box = [derive_seed(0, "flashlight-box", e) for e in (0, 2)]
    assert backend.calls == [("flashlight-box", tuple(box)),
                             ("fea-flashlight", (derive_seed(0, "fea-flashlight", 1),))]
    assert {p.name: p.read_bytes() for p in out.iterdir()} == kept
    # The progress bar counts every episode and frame once when calls span archives.
    argv = ["--out", str(tmp_path / "cli"), "--scenarios", "flashlight-box,fea-flashlight",
            *sum((["--set", s] for s in SMALL + ["episodes_per_archive=1", "batch_size=2"]), [])]
    assert cli.main(argv, backend=FakeBackend()) == 0
    err = capsys.readouterr().err
    assert "episodes 6/6" in err and "36/36" in err


def test_crash_after_a_call_spanning_archives_keeps_the_completed_one(tmp_path):
    out = tmp_path / "data"
    # flashlight-box: archives _00 (episodes 0, 1) and _01 (2, 3); calls (0, 1 | 2) and (3).
    sets = ("episodes_per_scenario=4", "episodes_per_archive=2", "batch_size=3")
    with pytest.raises(RuntimeError, match="simulated crash"):
        _run(out, *sets, backend=FakeBackend(fail_on_call=1), scenarios=["flashlight-box"])
    assert sorted(p.name for p in out.iterdir()) == ["flashlight_box_00.zip"]  # no temporary file left
    meta = open_dataset(out).archive("flashlight_box_00.zip").metadata
    assert meta["requested_seeds"] == [derive_seed(0, "flashlight-box", e) for e in (0, 1)]
    result, backend = _run(out, *sets, scenarios=["flashlight-box"])
    assert [p.name for p in result["written"]] == ["flashlight_box_01.zip"] and len(backend.calls) == 1
    _run(tmp_path / "fresh", *sets, scenarios=["flashlight-box"])
    for path in out.iterdir():
        assert path.read_bytes() == (tmp_path / "fresh" / path.name).read_bytes()


class PrecompilingBackend(FakeBackend):
    """A FakeBackend with ``precompile``; logs when each scenario's compile ended and when it was
    first recorded."""

    def __init__(self, fail_scenario=None):
        super().__init__()
        import threading

        self.events, self.fail_scenario, self.lock = [], fail_scenario, threading.Lock()

    def precompile(self, scenario, cfg):
        time.sleep(0.05)
        with self.lock:
            self.events.append(("compiled", scenario))
        if scenario == self.fail_scenario:
            raise ValueError("no executable")

    def record_episodes(self, scenario, cfg, seeds, progress=None):
        with self.lock:
            self.events.append(("recorded", scenario))
        return super().record_episodes(scenario, cfg, seeds, progress)


def test_generator_compiles_later_scenarios_in_the_background(tmp_path):
    """Each scenario after the first is precompiled once, finished before its first recording
    call; a failed compile stops the run naming the scenario, and archives already written stay."""
    scenarios = ["flashlight-box", "flashlight-coca", "waterbottle-coca"]
    sizes = ("episodes_per_scenario=2", "episodes_per_archive=2", "batch_size=2")
    _, backend = _run(tmp_path / "a", *sizes, backend=PrecompilingBackend(), scenarios=scenarios)
    assert sorted(s for e, s in backend.events if e == "compiled") == sorted(scenarios[1:])
    for s in scenarios[1:]:
        assert backend.events.index(("compiled", s)) < backend.events.index(("recorded", s))
    with pytest.raises(RuntimeError, match="compiling the recording step of waterbottle-coca failed: no executable"):
        _run(tmp_path / "b", *sizes, backend=PrecompilingBackend("waterbottle-coca"), scenarios=scenarios)
    assert sorted(p.name for p in (tmp_path / "b").glob("*.zip")) == [archive_name("flashlight-box", 0),
                                                                      archive_name("flashlight-coca", 0)]


def test_make_data_config_records_episodes_of_300_to_600_frames():
    """Issue 3's episode length, on the real SimConfig (make demo overrides it to 64 for its budget)."""
    from chronodreamer_jax import sim
    from experiments import demo

    config = gen.load_config("demo", [], sim)
    cfg = gen.build_sim_config(config, sim)
    assert 300 <= cfg.frames_per_episode <= 600 and cfg.image_size == 64
    assert config["episodes_per_scenario"] == 32 and cfg.batch_size == config["batch_size"]
    assert sim.SimConfig.paper().frames_per_episode in range(300, 601)
    assert demo.DEMO_FRAMES_PER_EPISODE < cfg.frames_per_episode
