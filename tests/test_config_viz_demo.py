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
    assert strip.shape == (48 + 4, 10 * 50 + 2, 3)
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
