"""Tests of config overrides, the picture helpers and the demo's splat stage."""

import json

import numpy as np
import pytest
from PIL import Image

from chronodreamer_jax import viz
from chronodreamer_jax.config import apply_overrides, parse_value

BASE = {"train": {"batch_size": 8, "lr": 3e-4, "use_mup": False, "levels": (8, 8, 5), "name": "demo"},
        "seed": 0, "note": None}


def test_apply_overrides_sets_nested_values_and_keeps_the_original():
    out = apply_overrides(BASE, ["train.batch_size=16", "train.lr=1e-3", "train.use_mup=true", "seed=3",
                                 "train.levels=(4,4)", "train.name=paper", "note=hello"])
    assert out["train"] == {"batch_size": 16, "lr": 1e-3, "use_mup": True, "levels": (4, 4), "name": "paper"}
    assert out["seed"] == 3 and out["note"] == "hello"
    assert BASE["train"]["batch_size"] == 8
    assert apply_overrides(BASE, ["train.lr=1"])["train"]["lr"] == 1.0


@pytest.mark.parametrize("override, message", [
    ("train.batchsize=16", "unknown config key 'train.batchsize'"),
    ("model.depth=2", "unknown config key 'model'"),
    ("train.batch_size=1.5", "expected an int"),
    ("train.use_mup=1", "expected a bool"),
    ("train=3", "is a section"),
    ("seed", "not of the form key=value"),
])
def test_apply_overrides_rejects_bad_overrides(override, message):
    with pytest.raises(ValueError, match=message):
        apply_overrides(BASE, [override])


def test_parse_value():
    assert parse_value("3") == 3 and parse_value("2.5") == 2.5 and parse_value("abc") == "abc"
    assert parse_value("None") is None and parse_value("[1, 2]") == [1, 2]


def test_image_grid_tiles_with_padding_and_checks_shapes(tmp_path):
    a = np.zeros((4, 5, 3), np.float32)
    b = np.ones((4, 5, 3), np.float32)
    grid = viz.image_grid([[a, b], [b]], pad=1)
    assert grid.shape == (2 * 5 + 1, 2 * 6 + 1, 3) and grid.dtype == np.uint8
    assert (grid[1:5, 1:6] == 0).all() and (grid[1:5, 7:12] == 255).all() and (grid[6:10, 1:6] == 255).all()
    with pytest.raises(ValueError, match="all images must be"):
        viz.image_grid([[a, np.zeros((3, 5, 3))]])
    path = viz.save_png(str(tmp_path / "sub" / "g.png"), grid)
    np.testing.assert_array_equal(np.asarray(Image.open(path)), grid)
    gif = viz.save_gif(str(tmp_path / "a.gif"), np.stack([a, b, a]))
    assert Image.open(gif).n_frames == 3
    np.testing.assert_allclose(viz.to_float01(np.array([0, 51, 255], np.uint8)), [0.0, 0.2, 1.0])
    assert viz.to_float01(b).dtype == np.float32 and viz.to_uint8(viz.to_float01(grid)).tolist() == grid.tolist()
    with pytest.raises(ValueError, match="save_gif needs"):
        viz.save_gif(str(tmp_path / "b.gif"), a)


def test_demo_splat_stage_writes_pictures_of_the_scripted_contacts(tmp_path):
    from experiments.demo import run_splat_demo, scripted_contacts

    points, forces, valid = scripted_contacts(10)
    assert points.shape == (10, 4, 3) and valid[5].sum() >= 2 and not valid[0].any()
    summary = run_splat_demo(str(tmp_path), num_frames=10, size=48)
    strip = np.asarray(Image.open(summary["png"]))
    # One labelled row of the 10 frames, enlarged 2x (96 pixels each, 2 between), title and times above.
    assert strip.shape[1] == 8 + 10 * (96 + 2) and strip.shape[0] == 20 + 16 + 2 + 96 + 2
    lit = summary["lit_fraction_per_frame"]
    assert lit[0] == 0.0 and max(lit) > 0.005  # nothing before the press, visible splats after it
    json.dumps(summary)


def test_demo_keeps_its_48_frame_episodes_and_12_prior_epochs_over_make_datas_config(tmp_path, monkeypatch):
    """make data records 300-frame episodes and make train pre-trains 4 epochs; make demo overrides both."""
    import data_gen.__main__ as data_cli
    from data_gen import generate as gen
    from experiments import demo
    from experiments import train as train_mod
    from tests.test_data_fakes import FakeBackend

    seen = {}

    def fake_data_main(argv):
        args = data_cli.build_parser().parse_args(argv)  # the CLI's own parsing of the demo's argv
        seen["data"] = gen.load_config(args.config, args.overrides, FakeBackend())
        return 0

    class Stop(Exception):
        pass

    def fake_train(config, out):
        seen["train"] = config
        raise Stop

    monkeypatch.setattr(data_cli, "main", fake_data_main)
    monkeypatch.setattr(train_mod, "train", fake_train)
    demo.run_pipeline(str(tmp_path), ["data"])
    assert seen["data"]["sim"]["frames_per_episode"] == demo.DEMO_FRAMES_PER_EPISODE == 48
    assert seen["data"]["episodes_per_scenario"] == 32
    assert gen.load_config("demo", [], FakeBackend())["sim"]["frames_per_episode"] == 300
    with pytest.raises(Stop):
        demo.run_pipeline(str(tmp_path), ["world_model"])
    assert seen["train"]["train"]["step_prior_epochs"] == demo.DEMO_STEP_PRIOR_EPOCHS == 12
    assert train_mod.build_config("demo", [])["train"]["step_prior_epochs"] == 4


def _solid(colour, shape=(4, 5)):
    return np.broadcast_to(np.asarray(colour, np.uint8), shape + (3,)).copy()


def _box_of(image, colour):
    """(rows, columns) index ranges holding exactly ``colour``, and its pixel count."""
    ys, xs = np.nonzero((image == np.asarray(colour, np.uint8)).all(axis=-1))
    return (ys.min(), ys.max() + 1), (xs.min(), xs.max() + 1), len(ys)


def test_labelled_image_grid_places_scaled_images_in_rows_with_labels_and_blanks():
    red, green, blue = (200, 0, 0), (0, 200, 0), (0, 0, 200)
    plain = viz.labelled_image_grid([[_solid(red), None], [_solid(green), _solid(blue)]],
                                    row_labels=["first row", "second"], scale=3, pad=2)
    assert plain.dtype == np.uint8 and plain.ndim == 3 and plain.shape[2] == 3
    (ry, rx, rn), (gy, gx, gn), (by, bx, bn) = (_box_of(plain, c) for c in (red, green, blue))
    # Each image is its 4 x 5 pixels repeated 3 x 3 times, in one solid block.
    assert rn == gn == bn == 12 * 15 and ry[1] - ry[0] == 12 and rx[1] - rx[0] == 15
    assert rx == gx and gy == by and bx[0] == gx[1] + 2 and gy[0] == ry[1] + 2
    # The blank cell right of the red image stays white; the labels are drawn left of the images.
    assert (plain[ry[0] : ry[1], bx[0] : bx[1]] == 255).all()
    assert (plain[:, : rx[0]] < 128).any() and rx[0] > 20
    headed = viz.labelled_image_grid([[_solid(red), None], [_solid(green), _solid(blue)]],
                                     row_labels=["first row", "second"], column_labels=["a", "b"],
                                     title="a title", scale=3, pad=2)
    assert headed.shape[1] == plain.shape[1] and headed.shape[0] > plain.shape[0]
    assert (headed[: _box_of(headed, red)[0][0]] < 128).any()  # title and column labels above the images
    for rows, kwargs, message in [
        ([[None]], {"row_labels": ["x"]}, "at least one image"),
        ([[_solid(red)]], {"row_labels": ["x", "y"]}, "2 row labels for 1 rows"),
        ([[_solid(red), _solid(red, (3, 5))]], {"row_labels": ["x"]}, "all images must be"),
        ([[_solid(red)]], {"row_labels": ["x"], "column_labels": ["a", "b"]}, "2 column labels for 1 columns"),
        ([[_solid(red)]], {"row_labels": ["x"], "scale": 0}, "scale must be >= 1"),
    ]:
        with pytest.raises(ValueError, match=message):
            viz.labelled_image_grid(rows, **kwargs)


def test_rollout_figure_puts_the_future_right_of_the_prompt_and_the_model_under_the_simulator():
    colours = {"prompt_rgb": (250, 0, 0), "prompt_splat": (250, 250, 0), "true_rgb": (0, 250, 0),
               "pred_rgb": (0, 0, 250), "true_splat": (0, 250, 250), "pred_splat": (250, 0, 250)}
    t_h, t_f = 3, 2
    stacks = {k: np.stack([_solid(c)] * (t_h if k.startswith("prompt") else t_f)) for k, c in colours.items()}
    args = [stacks[k] for k in ("prompt_rgb", "prompt_splat", "true_rgb", "pred_rgb", "true_splat", "pred_splat")]
    fig = viz.rollout_figure(*args, title="scene", scale=2)
    box = {k: _box_of(fig, c) for k, c in colours.items()}
    for k, (_, _, count) in box.items():
        assert count == len(stacks[k]) * 8 * 10, k
    # Rows top to bottom: simulator RGB, predicted RGB, simulator splats, predicted splats.
    assert box["prompt_rgb"][0] == box["true_rgb"][0]
    assert box["true_rgb"][0][1] < box["pred_rgb"][0][0] < box["prompt_splat"][0][0] < box["pred_splat"][0][0]
    assert box["prompt_splat"][0] == box["true_splat"][0]
    # The future columns start right of the prompt's, and the predictions stand under them.
    assert box["prompt_rgb"][1][1] < box["true_rgb"][1][0]
    assert box["pred_rgb"][1] == box["true_rgb"][1] == box["pred_splat"][1] == box["true_splat"][1]
    with pytest.raises(ValueError, match="3 prompt and 2 future frames"):
        viz.rollout_figure(args[0], args[1][:2], *args[2:])
    frames = viz.rollout_gif_frames(*args, title="scene", scale=2)
    assert frames.shape[0] == t_h + t_f and frames.dtype == np.uint8
    blue = np.asarray(colours["pred_rgb"], np.uint8)
    has_blue = [(f == blue).all(axis=-1).any() for f in frames]
    assert has_blue == [False] * t_h + [True] * t_f  # the model's cells are blank during the prompt
    assert all((f == np.asarray(colours["prompt_rgb"], np.uint8)).all(axis=-1).sum() == 80 for f in frames[:t_h])


def test_lit_frames_first_orders_uint8_splats_by_how_much_is_lit():
    splats = np.zeros((4, 3, 3, 3), np.uint8)
    splats[1, 0, 0] = 255          # one lit pixel
    splats[3] = 200                # a fully lit frame
    # Frames 0 and 2 are empty: they come last, in frame order (a negated uint8 sum put them first).
    assert viz.lit_frames_first(splats).tolist() == [3, 1, 0, 2]


def test_reconstruction_grid_puts_each_kinds_reconstructions_under_its_originals():
    red, dark = (240, 0, 0), (0, 0, 60)
    originals = {"rgb": np.stack([_solid(red, (16, 16))] * 3), "splat": np.stack([_solid(dark, (16, 16))] * 3)}
    recons = {"rgb": np.full((3, 16, 16, 3), 1.5, np.float32),  # out of range: clipped to white
              "splat": np.zeros((3, 16, 16, 3), np.float32)}
    grid = viz.reconstruction_grid(originals, recons, 2, title="step 3")
    (ry, rx, rn), (dy, dx, dn) = _box_of(grid, red), _box_of(grid, dark)
    assert rn == dn == 2 * 128 * 128  # two frames of each kind, enlarged 8x to 128 pixels
    assert rx == dx and dy[0] > ry[1] + 128  # the rgb reconstructions row stands between them
    below = grid[dy[1] + 2 : dy[1] + 2 + 128]
    for x0 in (dx[0], dx[1] - 128):  # the splat reconstructions under the splat originals
        assert (below[:, x0 : x0 + 128] == 0).all()
    with pytest.raises(ValueError, match="same kinds"):
        viz.reconstruction_grid(originals, {"rgb": recons["rgb"]}, 2)
    with pytest.raises(ValueError, match="count must be >= 1"):
        viz.reconstruction_grid(originals, recons, 0)


def test_judged_candidates_figure_has_the_history_then_one_row_per_candidate():
    hist, splat_c, rgb_c = (90, 90, 250), (250, 40, 40), (40, 250, 40)
    history = np.stack([_solid(hist)] * 3)
    splats = np.stack([np.stack([_solid(splat_c)] * 2)] * 4)        # 4 candidates x 2 future frames
    score, unsafe = np.array([0.01, 0.2, 0.0, 0.5]), np.array([False, True, False, True])
    fig = viz.judged_candidates_figure(history, splats, score, unsafe, oracle=[False, True, True, False],
                                       threshold=0.1, title="box", scale=2)
    (hy, hx, hn), (sy, sx, sn) = _box_of(fig, hist), _box_of(fig, splat_c)
    assert hn == 3 * 8 * 10 and sn == 4 * 2 * 8 * 10  # every frame, enlarged 2x
    assert hy[1] < sy[0] and hx[0] == sx[0]  # the history row above the candidates, left-aligned
    assert sy[1] - sy[0] == 4 * 8 + 3 * 2  # four candidate rows, 2 pixels apart
    with_rgb = viz.judged_candidates_figure(history, splats, score, unsafe,
                                            pred_rgb=np.stack([np.stack([_solid(rgb_c)] * 2)] * 4))
    (_, gx, gn), (_, sx2, _) = _box_of(with_rgb, rgb_c), _box_of(with_rgb, splat_c)
    assert gn == 4 * 2 * 8 * 10 and gx[1] < sx2[0]  # each row: predicted RGB, then the splats
    with pytest.raises(ValueError, match="4 candidates' splats but 3 scores"):
        viz.judged_candidates_figure(history, splats, score[:3], unsafe)
    with pytest.raises(ValueError, match="2 oracle labels"):
        viz.judged_candidates_figure(history, splats, score, unsafe, oracle=[True, False])


def test_demo_compile_ahead_waits_cancels_and_reports(capsys):
    """``await_compile_ahead``: waits for a started compile, cancels one not started (the stage
    compiles itself), and reports a failed one instead of failing the stage."""
    import concurrent.futures
    import threading

    from experiments.demo import await_compile_ahead

    release = threading.Event()
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=1)
    done = []
    futures = {"tokenizer": pool.submit(lambda: (release.wait(5), done.append("tokenizer"))),
               "world_model": pool.submit(lambda: done.append("world_model"))}
    await_compile_ahead(futures, "world_model")  # queued behind the tokenizer's: cancelled
    release.set()
    await_compile_ahead(futures, "tokenizer")
    assert done == ["tokenizer"] and futures == {}
    futures = {"plan": pool.submit(lambda: 1 / 0)}
    concurrent.futures.wait(futures.values())  # started (and failed): not cancellable
    await_compile_ahead(futures, "plan")
    assert "compiling ahead for the plan stage failed: ZeroDivisionError" in capsys.readouterr().out
    await_compile_ahead(futures, "plan")  # nothing left: a no-op
    pool.shutdown()


def test_demo_compiles_the_closed_loop_for_the_sim_config_the_dataset_records():
    """The compile ahead's SimConfig comes from the data stage's config; the planner's comes back
    from the archives' metadata (``experiments.plan.sim_config_of``). They must be equal for the
    planner to find the compiled pieces (``sim_functions`` is cached on it)."""
    import dataclasses

    from chronodreamer_jax.data.writer import to_json
    from data_gen import generate as gen
    from data_gen.__main__ import build_parser
    from experiments import demo
    from experiments.plan import sim_config_of

    for quick in (False, True):
        args = build_parser().parse_args(demo._stage_settings("runs/x", quick)["data_argv"])
        sim_cfg = gen.build_sim_config(gen.load_config(args.config, args.overrides))
        meta = {"sim": json.loads(json.dumps(to_json(dataclasses.asdict(sim_cfg))))}  # as archived

        class Dataset:
            def archives_of(self, scenario):
                return [type("Archive", (), {"metadata": meta})()]

        restored = sim_config_of(Dataset(), "flashlight-box")
        assert restored == sim_cfg and hash(restored) == hash(sim_cfg)
        assert sim_cfg.frames_per_episode == demo.DEMO_FRAMES_PER_EPISODE
