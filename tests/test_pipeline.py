"""The chain data -> token files -> world-model training -> evaluation, on a small fake dataset."""

import json
import logging
import os
import re

import jax
import numpy as np
import optax
import pytest
from PIL import Image

import data_gen.__main__ as data_cli
from chronodreamer_jax import tokenizer as tok
from chronodreamer_jax import train_utils
from chronodreamer_jax.data import open_dataset
from chronodreamer_jax.data.windows import TokenDataError, streams_from_dataset
from experiments import eval as eval_mod
from experiments import make_tokens
from experiments import train as train_mod
from tests.test_data_fakes import FakeBackend

# 16x16 frames -> 2x2 tokens; 4 FSQ levels of 4 = 256 codes = the tiny world model's 16^2 vocabulary.
TOK_CFG = tok.TokenizerConfig(image_size=16, base_channels=8, channel_multipliers=(1, 1), num_res_blocks=1,
                              num_mid_blocks=1, norm_groups=4, levels=(4, 4, 4, 4))


def _fake_data(out, scenarios: str, episodes: int, per_archive: int, frames: int) -> None:
    """A FakeBackend dataset of 16x16 frames under ``out`` (``data_gen``'s CLI, as ``make data``)."""
    argv = ["--out", str(out), "--scenarios", scenarios, "--no-progress",
            "--set", f"episodes_per_scenario={episodes}", "--set", f"episodes_per_archive={per_archive}",
            "--set", "batch_size=2", "--set", f"sim.frames_per_episode={frames}", "--set", "sim.image_size=16"]
    assert data_cli.main(argv, backend=FakeBackend()) == 0


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    root = tmp_path_factory.mktemp("pipeline")
    data = root / "data"
    _fake_data(data, "flashlight-box", episodes=4, per_archive=2, frames=10)
    tok_run = root / "tokenizer"
    params = tok.init(jax.random.PRNGKey(0), TOK_CFG)
    train_utils.save_config(str(tok_run), {"model": TOK_CFG.to_dict()})
    manager = train_utils.build_checkpoint_manager(str(tok_run / "checkpoints"))
    train_utils.save_checkpoint(manager, train_utils.make_state(params, optax.adam(1e-3).init(params), 3), force=True)
    manager.wait_until_finished()
    manager.close()
    return root, data, tok_run, params


def test_make_tokens_writes_token_files_and_resumes(pipeline):
    root, data, tok_run, params = pipeline
    summaries = make_tokens.tokenize_dataset(str(data), str(tok_run), batch_size=8, progress=False)
    assert len(summaries) == 2 and not any(s.get("skipped") for s in summaries)
    ds = open_dataset(data)
    archive = ds.archives[0]
    video = archive.tokens("video.bin")
    assert isinstance(video, np.memmap) and video.shape == (20, 2, 2) and video.dtype == np.uint32
    expected = np.asarray(tok.encode(params, TOK_CFG, archive.frames("rgb_ego")))
    np.testing.assert_array_equal(video, expected)
    np.testing.assert_array_equal(archive.tokens("contact_splat.bin"),
                                  np.asarray(tok.encode(params, TOK_CFG, archive.frames("contact_splat"))))
    np.testing.assert_array_equal(archive.segment_ids(), np.repeat([0, 1], 10))
    meta = archive.metadata
    assert meta["tokens_per_frame"] == 4 and meta["codebook_size"] == 256 and meta["tokenizer"]["step"] == 3
    ds.close()
    again = make_tokens.tokenize_dataset(str(data), str(tok_run), batch_size=8, progress=False)
    assert all(s.get("skipped") for s in again)  # same tokenizer: nothing to redo


def _wm_config(data):
    config = train_mod.build_config("tiny", [
        "data.source=dataset", f"data.root={data}", "data.holdout_every=2", "data.prefetch=1",
        "model.S=4", "train.steps=6", "train.log_every=2", "train.ckpt_every=3"])
    return config


# The scenario loop's jitted calls, as jax's compile log names them.
_EVAL_CALLS = ("teacher_forced_metrics", "next_frame_metrics", "_generate", "<lambda>")


def _compiles_by_thread(records) -> dict:
    """``{function: [thread names]}`` of the XLA compiles in ``records`` of ``_EVAL_CALLS``."""
    out: dict = {}
    for r in records:
        m = re.match(r"Finished XLA compilation of jit\((.+?)\) in", r.getMessage())
        if m and m.group(1) in _EVAL_CALLS:
            out.setdefault(m.group(1), []).append(r.threadName)
    return out


def test_train_on_token_files_then_evaluate(pipeline, caplog):
    root, data, tok_run, _ = pipeline
    make_tokens.tokenize_dataset(str(data), str(tok_run), batch_size=8, progress=False)
    run = root / "wm"
    summary = train_mod.train(_wm_config(data), str(run), progress=False)
    assert summary["status"] == "finished" and summary["step"] == 6
    assert summary["curves"] == str(run / "curves.png") and (run / "curves.png").exists()
    assert summary["held_out_archives"] and summary["held_out_archives"][0].endswith("flashlight_box_01.zip")
    assert all(np.isfinite(l) for _, l in summary["losses"])
    # Batch 3 (3 rollouts, 3 windows per teacher-forced batch): shapes no other test compiles, so the
    # compile log shows where each program compiles. The global flag (jax.log_compiles() is a
    # thread-local context) so that the background thread logs too.
    jax.config.update("jax_log_compiles", True)
    try:
        with caplog.at_level(logging.WARNING):
            ahead = eval_mod.evaluate(str(run), str(tok_run), str(run / "eval_ahead"), max_rollouts=3, batch_size=3)
    finally:
        jax.config.update("jax_log_compiles", False)
    by_thread = _compiles_by_thread(caplog.records)
    # Every shape compiled in the compile thread (next_frame_metrics twice: its last batch has fewer
    # real rows): the loop found each one ready. The rollouts' two decodes (the "<lambda>"s) too;
    # the event rules' own decode compiles in the main thread.
    assert by_thread.get("next_frame_metrics", []) == ["eval-compile_0"] * 2, by_thread
    for name in ("teacher_forced_metrics", "_generate"):
        assert by_thread.get(name, []) == ["eval-compile_0"], (name, by_thread)
    assert sum(t.startswith("eval-compile") for t in by_thread["<lambda>"]) == 2
    in_loop = eval_mod.evaluate(str(run), str(tok_run), str(run / "eval_in_loop"), max_rollouts=3, batch_size=3,
                                compile_ahead=False)
    assert json.dumps(ahead, sort_keys=True) == json.dumps(in_loop, sort_keys=True)
    results = eval_mod.evaluate(str(run), str(tok_run), str(run / "eval"), max_rollouts=2, batch_size=2)
    r = results["scenarios"]["flashlight-box"]
    for key in ("video_acc", "video_acc_copy_last", "contact_acc", "contact_acc_copy_last"):
        assert 0.0 <= r["teacher_forced"][key] <= 1.0
    roll = r["rollout"]
    assert roll["rollouts"] == 2 and roll["future_frames"] == 2
    assert np.isfinite(roll["ssim"]) and np.isfinite(roll["joint_rmse"])
    assert {"precision", "recall", "f1"} <= set(roll["contact_event"])
    # The event rules are the scenario's own, fitted on its training archive's decoded splats.
    assert set(results["contact_threshold"]) == {"pooled", "flashlight-box"}
    assert roll["contact_threshold"] == results["contact_threshold"]["flashlight-box"]
    assert roll["contact_detector"] == results["contact_detector"]["flashlight-box"]
    for key in ("contact_event_copy_last_tokens", "contact_event_true_tokens", "contact_event_red_mass",
                "contact_event_copy_last_tokens_red_mass"):
        assert roll[key]["frames"] == roll["contact_event"]["frames"] == 2 * 2
    for name in ("eval.json", "flashlight-box_rollout.png", "flashlight-box_rollout.gif"):
        assert (run / "eval" / name).exists()
    sens = roll["action_sensitivity"]
    assert all(0.0 <= sens[k] <= 1.0 for k in sens if k.endswith("changed") or k.endswith("_from_last"))
    assert np.isfinite(sens["joints_rms_difference"])
    figures = r["figures"]
    assert figures[0]["png"] == "flashlight-box_rollout.png" and figures[0]["window"] == 0
    assert all(f["future_contact"] for f in figures[1:])  # a second figure only for a contact example
    for fig in figures:
        png = np.asarray(Image.open(run / "eval" / fig["png"]))
        assert png.ndim == 3 and png.shape[1] > png.shape[0]  # 4 rows of T frames, time left to right
        assert Image.open(run / "eval" / fig["gif"]).n_frames == 4  # T = 4: one frame per time step
    assert "| flashlight-box |" in eval_mod.results_table(results)
    json.loads((run / "eval" / "eval.json").read_text())
    # The training archives' split, for choosing a decoding rule without the held-out archives.
    on_train = eval_mod.evaluate(str(run), str(tok_run), str(run / "eval_train"), max_rollouts=2, batch_size=2,
                                 split="train")
    assert results["split"] == "held_out" and on_train["split"] == "train"
    assert on_train["contact_detector"] == results["contact_detector"]  # fitted on the training archives either way
    assert r["archives"] == ["flashlight_box_01.zip"]
    assert on_train["scenarios"]["flashlight-box"]["archives"] == ["flashlight_box_00.zip"]
    with pytest.raises(ValueError, match="split"):
        eval_mod.evaluate(str(run), str(tok_run), str(run / "eval_bad"), split="test")

    from experiments import copy_margin
    margins = copy_margin.main(["--checkpoint", str(run), "--margins", "0", "100", "--out", str(run / "margin.json")])
    assert margins == json.loads((run / "margin.json").read_text())
    for split in margins["splits"].values():
        scen = split["scenarios"]["flashlight-box"]  # the only scenario: its rows are the split's
        assert scen["tokens"] == split["tokens"] > 0 and scen["margins"] == split["margins"]
        assert split["margins"][1]["accuracy"] == pytest.approx(split["copy_last"])  # b = 100: copy-last


def test_training_refuses_a_dataset_without_tokens(tmp_path):
    data = tmp_path / "data"
    _fake_data(data, "flashlight-box", episodes=2, per_archive=2, frames=6)
    with pytest.raises(TokenDataError, match=r"flashlight_box_00.zip: cannot read token files"):
        streams_from_dataset(open_dataset(data), 256, 4)


def test_tokenizer_trains_on_dataset_frames_with_the_same_holdout(pipeline):
    from experiments.train_tokenizer import dataset_frames

    _, data, _, _ = pipeline
    train, held = dataset_frames(str(data), holdout_every=2, num_eval=5, seed=0)
    assert train["rgb"].shape == (20, 16, 16, 3) and train["splat"].shape == (20, 16, 16, 3)
    assert held["rgb"].shape == (5, 16, 16, 3) and train["rgb"].dtype == np.uint8
    ds = open_dataset(data)
    np.testing.assert_array_equal(train["rgb"], ds.archives[0].frames("rgb_ego"))  # archive 01 is held out
    ds.close()


def test_eval_tokenizer_on_a_dataset_reports_each_scenario(tmp_path, pipeline):
    """``eval_tokenizer --dataset``: per scenario and kind, PSNR / SSIM / codebook / throughput of
    that scenario's held-out frames only (checked against NumPy on the frames themselves)."""
    from experiments import eval_tokenizer as ev
    from chronodreamer_jax.tokenizer.metrics import psnr

    _, _, tok_run, params = pipeline
    data = tmp_path / "data"
    _fake_data(data, "flashlight-box,waterbottle-coca", episodes=2, per_archive=1, frames=6)
    result = ev.main(ev.parse_args(["--run", str(tok_run), "--dataset", str(data), "--holdout-every", "2",
                                    "--batch-size", "4", "--out", str(tmp_path / "eval")]))
    assert list(result["scenarios"]) == ["flashlight-box", "waterbottle-coca"]
    ds = open_dataset(data)
    for scenario, m in result["scenarios"].items():
        held = [a for a in ds.archives if a.scenario == scenario][1]  # holdout_every=2: the second archive
        for kind, field in (("rgb", "rgb_ego"), ("splat", "contact_splat")):
            frames = held.frames(field)
            recon = tok.decode(params, TOK_CFG, tok.encode(params, TOK_CFG, frames))
            expected = np.mean(np.minimum(np.asarray(psnr(recon, frames / 255.0)), 100.0))
            assert m[kind]["num_frames"] == 6
            np.testing.assert_allclose(m[kind]["psnr_db"], expected, rtol=1e-4)
            assert -1.0 <= m[kind]["ssim"] <= 1.0 and m[kind]["encode_frames_per_s"] > 0
            assert 1 <= m[kind]["codebook"]["codes_used"] <= 24
    ds.close()
    # The pooled contact numbers cover the held-out frames of both scenarios.
    assert result["contact"]["frames"]["held"] == 12
    saved = json.loads((tmp_path / "eval" / "eval_dataset.json").read_text())
    assert set(saved["scenarios"]) == {"flashlight-box", "waterbottle-coca"}
    assert "| waterbottle-coca | 6 |" in ev.scenario_table(result["scenarios"])


def test_contact_judge_is_calibrated_on_the_planned_scenarios_held_out_windows(tmp_path, pipeline):
    """experiments.plan's calibration takes the planned scenario's held-out windows only (all of
    them where that scenario has none), with the recorded future actions as the candidate."""
    from types import SimpleNamespace

    from chronodreamer_jax import model as wm
    from experiments import plan

    _, _, tok_run, _ = pipeline
    data = tmp_path / "data"
    _fake_data(data, "flashlight-box,waterbottle-coca", episodes=4, per_archive=2, frames=10)
    make_tokens.tokenize_dataset(str(data), str(tok_run), batch_size=8, progress=False)
    dataset = open_dataset(data)
    config = _wm_config(data)  # every 2nd archive of each scenario held out
    models = SimpleNamespace(wm_cfg=wm.WorldModelConfig.tiny().replace(S=4))
    chunks = []

    def rollout(key, video, joints, actions, candidates, contact):
        # A chunk of 3 windows as 3 candidates, each with its own history (N, T_h, ...).
        video = np.asarray(video)
        assert video.shape[0] == joints.shape[0] == actions.shape[0] == candidates.shape[0] == 3
        assert video.ndim == 3 and candidates.ndim == 3
        chunks.append(video)
        red = np.broadcast_to(video.mean(axis=(1, 2))[:, None, None, None, None] / 255.0,
                              (3, 2, 16, 16, 1)).astype(np.float32)
        return None, np.concatenate([red, np.zeros_like(red), np.zeros_like(red)], -1), None

    held = {a.scenario: a for a in dataset.archives if str(a.path).endswith("_01.zip")}
    for scenario, expected in (("waterbottle-coca", ["waterbottle-coca"]), ("flashlight-box", ["flashlight-box"]),
                               ("fea-flashlight", ["flashlight-box", "waterbottle-coca"]),
                               (None, ["flashlight-box", "waterbottle-coca"])):
        chunks.clear()
        judge, info = plan.calibrate_contact_judge(dataset, config, models, rollout, 0.2, max_windows=4,
                                                   scenario=scenario, chunk=3)
        # Chunks of 3, the last padded with copies of its last window, whose scores are dropped.
        assert len(chunks) == -(-info["windows"] // 3) and info["windows"] > 0
        seen = [w for c in chunks for w in c][: info["windows"]]
        for c in chunks:
            pad = 3 * len(chunks) - info["windows"] if c is chunks[-1] else 0
            assert all((c[-1] == c[-1 - k]).all() for k in range(pad + 1))
        # Each window's score is its own (the fake's red mass is its prompt's mean), in order.
        assert np.allclose(info["scores"], [w.mean() / 255.0 for w in seen], atol=1e-6)
        assert len(info["labels"]) == info["windows"] and info["scenarios"] == expected
        # Each window's prompt is the held-out archive's own tokens.
        prompts = {s: np.asarray(held[s].tokens("video.bin")).reshape(-1, 4) for s in expected}
        for prompt in seen:
            assert any(any((prompt[0] == t).all() for t in p) for p in prompts.values())
        assert np.isfinite(judge.threshold)
    dataset.close()
