"""`make demo`: the whole pipeline on a small CPU default, end to end.

Stages (each writes under the run folder, default ``runs/demo``):
  1. contact splats of a scripted contact sequence (a PNG strip and a GIF);
  2. a small DreamerBench dataset simulated in MJX (``data_gen``, demo config, all four scenarios);
  3. the ``small`` FSQ tokenizer trained on its ego RGB and contact splats, then the token files;
  4. the demo world model trained on the tokens, and its evaluation against copy-last-frame;
  5. a short closed-loop planner evaluation (contact judge, gate on and off on the same seeds).
A ``summary.json`` gathers every stage's numbers; the paths of the pictures are printed. While the
data stage simulates, a background thread compiles the later stages' train steps and the planner's
MJX step (``start_compiles_ahead``; ``--no-compile-ahead`` turns it off).
``--stages`` runs a subset (e.g. ``--stages splats``), ``--quick`` shrinks every stage further.
"""

from __future__ import annotations

import argparse
import json
import os
import threading
import time

import chronodreamer_jax  # noqa: F401  (sets the CPU XLA flag before jax starts)
import jax
import jax.numpy as jnp
import numpy as np

from chronodreamer_jax import viz
from chronodreamer_jax.splat import Camera, SplatConfig, camera_from_mujoco, render_contact_splat

STAGES = ("splats", "data", "tokenizer", "world_model", "plan")
# make demo simulates make data's 32 episodes per scenario at 48 frames (make data: 300), and
# pre-trains the step prior for 12 passes over their frame triples. 48 frames, the tokenizer's
# 300 steps, the step prior's 12 passes and the evaluation's 8 rollouts and 64 windows are cuts
# toward the 15-minute budget on 2 cores: with 64 frames and 500 tokenizer steps the demo took
# 15-20 minutes; with 48 frames, 400 steps, 20 passes and 16 rollouts 16 min 40 s at 6110fbf
# (docs/results.md, eighteenth and nineteenth sessions). The tokenizer's training PSNR is flat
# from about step 240 (19.6 dB at 320, 19.0 at 400 in that run).
DEMO_FRAMES_PER_EPISODE = 48
DEMO_STEP_PRIOR_EPOCHS = 12
DEMO_TOKENIZER_STEPS = 300
DEMO_EVAL_ROLLOUTS = 8


def scripted_contacts(num_frames: int, max_contacts: int = 4):
    """A press-slide-release sequence on the table plane z = 0: ``(T, N, 3)`` points and forces."""
    t = np.linspace(0.0, 1.0, num_frames)
    points = np.zeros((num_frames, max_contacts, 3), np.float32)
    forces = np.zeros((num_frames, max_contacts, 3), np.float32)
    valid = np.zeros((num_frames, max_contacts), bool)
    press = np.clip(np.sin(np.pi * t), 0, None)  # normal force ramps up then down
    for i in range(num_frames):
        x = -0.08 + 0.16 * t[i]  # the tool slides along +x
        for j, dy in enumerate((-0.012, 0.012)):  # two contact points under the tool
            points[i, j] = (x, dy, 0.0)
            # Normal force up from the table plus friction against the sliding direction.
            forces[i, j] = (-4.0 * press[i] * (0.2 < t[i] < 0.8), 0.0, 14.0 * press[i])
            valid[i, j] = press[i] > 0.05
        # A second object is knocked sideways in the second half: a contact that grows and fades.
        if t[i] > 0.45:
            k = (t[i] - 0.45) / 0.55
            points[i, 2] = (0.06, 0.07, 0.03)
            forces[i, 2] = (0.0, 20.0 * np.sin(np.pi * k), 2.0)
            valid[i, 2] = True
    return points, forces, valid


def demo_camera(height: int, width: int) -> Camera:
    """An ego-like camera 0.35 m above the table looking down and forward at the contacts."""
    eye = np.array([-0.25, 0.0, 0.30])
    target = np.array([0.0, 0.0, 0.0])
    back = eye - target
    back /= np.linalg.norm(back)  # MuJoCo camera z (looks along -z)
    right = np.cross(np.array([0.0, 0.0, 1.0]), back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    xmat = np.stack([right, up, back], axis=1)
    return camera_from_mujoco(eye, xmat, 60.0, height, width)


def run_splat_demo(out_dir: str, num_frames: int = 12, size: int = 96) -> dict:
    cfg = SplatConfig(height=size, width=size, m_max=20.0, r_min=1.5, r_max=5.0)
    points, forces, valid = scripted_contacts(num_frames)
    cam = demo_camera(size, size)
    cams = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (num_frames,) + x.shape), cam)
    start = time.perf_counter()
    frames = np.asarray(render_contact_splat(points, forces, valid, cams, cfg))
    seconds = time.perf_counter() - start
    # Enlarged 2x and labelled: the splats of a 96-pixel frame are a few pixels across.
    strip = viz.labelled_image_grid([list(frames)], row_labels=[""], column_labels=[f"t={t}" for t in range(num_frames)],
                                    title="scripted press-slide-release: red = force magnitude, green/blue = "
                                          "its image-plane direction", scale=2)
    png = viz.save_png(os.path.join(out_dir, "contact_splats.png"), strip)
    gif = viz.save_gif(os.path.join(out_dir, "contact_splats.gif"), frames, fps=6)
    lit = (frames.max(-1) > 0).mean(axis=(1, 2))
    return dict(png=png, gif=gif, frames=num_frames, image=[size, size], seconds_incl_compile=seconds,
                lit_fraction_per_frame=[round(float(x), 4) for x in lit])


def _timed(summary: dict, name: str, fn):
    t0 = time.perf_counter()
    print(f"\n=== {name} ===", flush=True)
    result = fn()
    summary[name] = result if isinstance(result, dict) else {"result": result}
    summary[name]["seconds"] = round(time.perf_counter() - t0, 1)
    print(f"=== {name}: {summary[name]['seconds']} s ===", flush=True)
    return result


def _stage_settings(out: str, quick: bool) -> dict:
    """Every stage's arguments, built once: the stages run with them, and the compiles ahead
    (``start_compiles_ahead``) compile for them."""
    data_root = os.path.join(out, "data")
    tok_run = os.path.join(out, "tokenizer")
    wm_run = os.path.join(out, "world_model")
    episodes = 4 if quick else 32  # the demo config's make data (its step prior overfits fewer)
    # make data's episodes, at 48 frames instead of its 300: the demo's 15-minute budget.
    data_argv = ["--config", "demo", "--out", data_root, "--set", f"episodes_per_scenario={episodes}",
                 "--set", "episodes_per_archive=2", "--set", f"batch_size={min(episodes, 8)}",
                 "--set", f"sim.frames_per_episode={DEMO_FRAMES_PER_EPISODE}"]
    tok_argv = ["--config", "small", "--out", tok_run, "--set", "data.source=dataset",
                "--set", f"data.root={data_root}", "--set", f"train.steps={200 if quick else DEMO_TOKENIZER_STEPS}",
                "--set", "train.eval_every=0"]
    # The step prior's 12 passes over the 48-frame data's triples (make train's config has 4 for
    # its 6.5x as many in 300-frame episodes).
    wm_overrides = [f"data.root={data_root}", f"train.steps={120 if quick else 300}",
                    f"train.step_prior_epochs={DEMO_STEP_PRIOR_EPOCHS}"]
    if quick:  # 2 archives per scenario: hold out every 2nd (the default every 4th holds out none)
        wm_overrides.append("data.holdout_every=2")
    plan_argv = ["--checkpoint", wm_run, "--tokenizer", tok_run, "--scenario", "flashlight-box",
                 "--episodes", "1" if quick else "2", "--frames", "12" if quick else "20",
                 "--out", os.path.join(out, "plan")]
    return dict(data_root=data_root, tok_run=tok_run, wm_run=wm_run, data_argv=data_argv, tok_argv=tok_argv,
                wm_overrides=wm_overrides, plan_argv=plan_argv)


def start_compiles_ahead(settings: dict, stages) -> dict:
    """Compiles the biggest programs of the later stages in one background thread while the data
    stage simulates: the tokenizer's and the world model's train steps and the planner's MJX
    pieces. Their shapes come from the configs alone, and each stage then finds its executable
    in JAX's cache (the same program, so the same results). The simulation leaves part of the
    second core idle; the thread runs at a lower priority so that it takes only that.

    Returns ``{stage: future}``; ``await_compile_ahead`` before a stage waits for its compile.
    """
    import concurrent.futures

    from data_gen import generate as data_generate
    from data_gen.__main__ import build_parser as data_parser
    from experiments import plan as plan_mod
    from experiments import train as train_mod
    from experiments import train_tokenizer

    jobs = {}
    if "tokenizer" in stages:
        tok_args = train_tokenizer.parse_args(settings["tok_argv"])
        tok_config = train_tokenizer.build_config(tok_args.config, tok_args.set or [])
        jobs["tokenizer"] = lambda: train_tokenizer.precompile(tok_config)
    if "world_model" in stages or "plan" in stages:
        wm_config = train_mod.build_config("demo", settings["wm_overrides"])
    if "world_model" in stages:
        jobs["world_model"] = lambda: train_mod.precompile(wm_config)
    if "plan" in stages:
        from chronodreamer_jax.planner.closed_loop import sim_functions
        from chronodreamer_jax.sim import SCENARIOS

        plan_args = plan_mod.parse_args(settings["plan_argv"])
        data_args = data_parser().parse_args(settings["data_argv"])
        # The closed loop's SimConfig is the one the dataset records (experiments.plan.sim_config_of):
        # the data stage's, which its config gives before a frame is simulated.
        sim_cfg = data_generate.build_sim_config(data_generate.load_config(data_args.config, data_args.overrides))
        model_cfg = train_mod.build_model_config(wm_config)
        horizon = model_cfg.T - model_cfg.num_history_frames
        scenarios = [s for s in plan_args.scenarios.split(",") if s] or list(SCENARIOS)
        jobs["plan"] = lambda: [sim_functions(s, sim_cfg, horizon, plan_args.candidates).precompile()
                                for s in scenarios]

    def lowered_priority(job):
        def run():
            try:  # Linux: the nice value of this thread only
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)
            except (AttributeError, OSError):
                pass
            return job()
        return run

    pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="demo-compile")
    futures = {name: pool.submit(lowered_priority(job)) for name, job in jobs.items()}
    pool.shutdown(wait=False)
    return futures


def await_compile_ahead(futures: dict, stage: str) -> None:
    """Waits for ``stage``'s compile ahead if it has started (cancels it if not: the stage compiles
    its programs itself); a failed compile is reported, and the stage then compiles them itself."""
    future = futures.pop(stage, None)
    if future is None or future.cancel():
        return
    t0 = time.perf_counter()
    try:
        future.result()
    except Exception as err:  # the stage compiles the same programs itself, and fails there if it must
        print(f"(compiling ahead for the {stage} stage failed: {type(err).__name__}: {err})", flush=True)
    waited = time.perf_counter() - t0
    if waited > 1.0:
        print(f"(waited {waited:.1f} s for the {stage} stage's compile ahead)", flush=True)


def run_pipeline(out: str, stages, quick: bool = False, compile_ahead: bool = True) -> dict:
    summary: dict = {}
    settings = _stage_settings(out, quick)
    data_root, tok_run, wm_run = settings["data_root"], settings["tok_run"], settings["wm_run"]
    if "splats" in stages:
        _timed(summary, "splats", lambda: run_splat_demo(out))
    # Only behind a data stage: that is where a core is left idle.
    compiles = start_compiles_ahead(settings, stages) if compile_ahead and "data" in stages else {}
    if "data" in stages:
        import data_gen.__main__ as data_cli

        def data_stage():
            # The demo data config validates every archive at the end (exit 0 only if all agree
            # with their metadata), so the stage does not read them a second time.
            code = data_cli.main(settings["data_argv"])
            if code != 0:
                raise RuntimeError(f"data generation or its validation failed (exit {code})")
            return {"root": data_root, "ok": True}

        _timed(summary, "data", data_stage)
    if "tokenizer" in stages:
        from experiments import eval_tokenizer, make_tokens, train_tokenizer

        def tokenizer_stage():
            await_compile_ahead(compiles, "tokenizer")
            result = train_tokenizer.main(train_tokenizer.parse_args(settings["tok_argv"]))
            tokens = make_tokens.tokenize_dataset(data_root, tok_run)
            return {"train": result, "archives_tokenized": len(tokens)}

        _timed(summary, "tokenizer", tokenizer_stage)
    if "world_model" in stages:
        from experiments import eval as eval_mod
        from experiments import train as train_mod

        def world_model_stage():
            await_compile_ahead(compiles, "world_model")
            config = train_mod.build_config("demo", settings["wm_overrides"])
            result = train_mod.train(config, wm_run)
            # 8 rollouts and 64 teacher-forced windows per scenario (make train's evaluation: 64
            # and 128) for the demo's 15-minute budget.
            evaluation = eval_mod.evaluate(wm_run, tok_run, os.path.join(wm_run, "eval"),
                                           max_rollouts=DEMO_EVAL_ROLLOUTS,
                                           max_windows=64)
            print(eval_mod.results_table(evaluation))
            return {"train": {k: v for k, v in result.items() if k != "losses"},
                    "final_loss": result["losses"][-1][1] if result["losses"] else None, "eval": evaluation}

        _timed(summary, "world_model", world_model_stage)
    if "plan" in stages:
        from experiments import plan as plan_mod

        def plan_stage():
            await_compile_ahead(compiles, "plan")
            results = plan_mod.run(plan_mod.parse_args(settings["plan_argv"]))
            print(plan_mod.results_table(results))
            return results

        _timed(summary, "plan", plan_stage)
    for stage in list(compiles):  # a stage that failed before its wait
        compiles.pop(stage).cancel()
    return summary


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="runs/demo", help="run folder")
    parser.add_argument("--stages", default=",".join(STAGES), help=f"comma list of {', '.join(STAGES)}")
    parser.add_argument("--quick", action="store_true", help="smaller data and fewer steps")
    parser.add_argument("--no-compile-ahead", dest="compile_ahead", action="store_false",
                        help="compile each stage's programs in that stage, not while the data stage simulates")
    args = parser.parse_args(argv)
    stages = [s for s in args.stages.split(",") if s]
    unknown = sorted(set(stages) - set(STAGES))
    if unknown:
        parser.error(f"unknown stages {unknown}; known: {', '.join(STAGES)}")
    os.makedirs(args.out, exist_ok=True)
    t0 = time.perf_counter()
    summary = run_pipeline(args.out, stages, args.quick, args.compile_ahead)
    summary["total_seconds"] = round(time.perf_counter() - t0, 1)
    path = os.path.join(args.out, "summary.json")
    with open(path, "w") as fh:
        json.dump(summary, fh, indent=2, default=str)
    print("\nwritten:")
    for root, _, files in sorted(os.walk(args.out)):
        if "checkpoints" in root or os.path.basename(root) == "data":
            continue
        for name in sorted(files):
            if name.endswith((".png", ".gif", ".json")):
                print(f"  {os.path.join(root, name)}")
    print(f"summary: {path} (total {summary['total_seconds']} s)")
    return summary


if __name__ == "__main__":
    main()
