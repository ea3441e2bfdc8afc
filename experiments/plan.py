"""Closed-loop planner evaluation: ``python -m experiments.plan --checkpoint RUN --tokenizer RUN ...``.

Per scenario and seed, the same episode runs twice in MJX: with the gate off (the OU joystick's
commands are executed) and on (each world-model period the planner rolls out N candidates with
the world model, the judge rejects unsafe ones, up to 3 rounds, then a retreat upward). Reported:
arm-object collision rate from the simulator's contacts, retreats, task progress (distance the
tool travelled), planning latency, and each judged candidate's verdict against the oracle (MJX
replay from the true state): precision, recall and AUROC of the judge.

Judges: ``contact`` (default; its threshold is calibrated on the planned scenario's held-out
dataset windows to ``--fpr``), ``vlm`` (``--judge-url``, ``--judge-model``, key from ``$CHRONODREAMER_JUDGE_API_KEY``),
``oracle``. Writes ``plan.json`` and ``plan.png`` under ``--out``, and per scenario
``plan_judged_{scenario}.png``: one planning round of the first gated episode (the first that
rejected a candidate) as the judge saw it, each candidate's predicted contact splats (and RGB,
for the VLM judge) with its score, verdict and the oracle's label.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import json
import os
import time

import chronodreamer_jax  # noqa: F401  (CPU XLA flag before jax starts)
import jax
import jax.numpy as jnp
import numpy as np

from chronodreamer_jax import evaluation as ev
from chronodreamer_jax import tokenizer as tok
from chronodreamer_jax import viz
from chronodreamer_jax.data import open_dataset
from chronodreamer_jax.data.windows import streams_from_dataset, window_starts
from chronodreamer_jax.planner.closed_loop import ClosedLoopConfig, OracleJudge, run_episode, sim_functions
from chronodreamer_jax.planner.judges import ContactJudge, VLMJudge, contact_scores, judge_needs_rgb
from chronodreamer_jax.planner.loop import PlannerConfig
from chronodreamer_jax.planner.rollout import RolloutModels, make_rollout
from chronodreamer_jax.sim import SCENARIOS, SimConfig
from chronodreamer_jax.sim.render import EpisodeRenderer
from chronodreamer_jax.tokenizer.checkpoint import load_tokenizer
from experiments.eval import (_episode_frames, add_decoding_args, contact_event_rules, load_world_model,
                             override_decoding, split_archives)


def sim_config_of(dataset, scenario: str) -> SimConfig:
    """The simulator settings the dataset was generated with (its metadata), for the closed loop."""
    meta = dataset.archives_of(scenario)[0].metadata
    sim = dict(meta.get("sim") or {})
    base = SimConfig()
    fields = {f.name for f in dataclasses.fields(SimConfig)}
    kwargs = {k: (tuple(v) if isinstance(v, list) else v) for k, v in sim.items() if k in fields and k != "splat"}
    if "splat" in sim and isinstance(sim["splat"], dict):
        from chronodreamer_jax.splat import SplatConfig

        kwargs["splat"] = SplatConfig(**sim["splat"])
    return dataclasses.replace(base, **kwargs)


def fit_judge_detector(dataset, config, models: RolloutModels, scenario: str) -> ev.ContactEventDetector:
    """The evaluation's contact-event rule for ``scenario`` (``experiments.eval.contact_event_rules``
    on its training archives' decoded splats; the pooled one if it has none of its own)."""
    train, _ = split_archives(dataset, config)
    train = [a for a in train if a.scenario == scenario] or train  # contact_event_rules refuses none
    cfg = models.wm_cfg
    side = int(np.sqrt(cfg.S))
    decode = jax.jit(lambda t: tok.decode(models.tok_params, models.tok_cfg, t))
    detectors, _ = contact_event_rules(train, decode, side, side)
    return detectors.get(scenario, detectors["pooled"])


def calibrate_contact_judge(dataset, config, models: RolloutModels, rollout, fpr: float,
                            max_windows: int = 96, seed: int = 0, scenario: str | None = None,
                            detector: ev.ContactEventDetector | None = None,
                            chunk: int = PlannerConfig.num_candidates) -> tuple[ContactJudge, dict]:
    """Threshold of the contact judge from predicted splats of held-out windows (their recorded
    actions) against "the arm touches an object in the future frames"; with ``detector`` the
    judge scores by it (``judges.contact_scores``). ``rollout`` is ``make_rollout``'s, given
    ``chunk`` windows at a time as one history per candidate (the last chunk padded with copies of
    its last window): with ``chunk`` = the planner's candidates, the planner's own compile.

    With ``scenario``, only that scenario's held-out archives (all of them if it has none): every
    splat draws the resting contacts too, whose red mass differs by scene (the beams of
    fea-flashlight stand on the table all the time), so a threshold fitted over all scenes sits
    above the contacts of the others."""
    if chunk < 1:
        raise ValueError(f"calibrate_contact_judge: chunk must be >= 1, got {chunk}")
    cfg = models.wm_cfg
    t_h = cfg.num_history_frames
    _, held = split_archives(dataset, config)
    held = held or dataset.archives
    if scenario is not None:
        held = [a for a in held if a.scenario == scenario] or held
    video, joints, hist_actions, future_actions, contact, labels = [], [], [], [], [], []
    for archive in held:
        stream = streams_from_dataset(dataset, cfg.vocab_size, cfg.S, [archive])[0]
        starts = window_starts(stream.segment_ids, cfg.T)[:: max(1, cfg.T // 2)]
        for t in starts[: max(1, max_windows // len(held))]:
            frames = np.arange(t, t + cfg.T)
            labels.append(bool(_episode_frames(archive, "collision", frames)[t_h:].any()))
            video.append(stream.video[t : t + t_h])
            joints.append(stream.joints[t : t + t_h])
            hist_actions.append(stream.actions[t : t + t_h])
            future_actions.append(stream.actions[t + t_h : t + cfg.T])
            contact.append(stream.contact[t : t + t_h])
    arrays = [np.asarray(video, np.int32), np.asarray(joints, np.float32), np.asarray(hist_actions, np.float32),
              np.asarray(future_actions, np.float32), np.asarray(contact, np.int32)]
    key = jax.random.PRNGKey(seed)
    scores = []
    for lo in range(0, len(labels), chunk):
        key, sub = jax.random.split(key)
        take = np.minimum(np.arange(lo, lo + chunk), len(labels) - 1)  # pads with the last window
        v, q, a, cand, c = (x[take] for x in arrays)
        _, splat, _ = rollout(sub, v, q, a, cand, c if cfg.contact_input else None)
        # The whole chunk as the rollout returns it, scored as the planner's judge scores its rounds
        # (one compiled scorer for every chunk); the padded rows' scores are dropped after.
        scores.extend(float(x) for x in contact_scores(splat, detector)[: min(chunk, len(labels) - lo)])
    scores, labels = np.asarray(scores), np.asarray(labels)
    if (~labels).sum() == 0:
        judge = ContactJudge(threshold=float(np.max(scores)), detector=detector)
    else:
        judge = ContactJudge.calibrate(scores, labels, fpr, detector=detector)
    info = {"windows": len(scores), "positives": int(labels.sum()), "threshold": judge.threshold,
            "score": "red_mass" if detector is None else "detector",
            "auroc": ev.auroc(scores, labels), "target_fpr": fpr,
            "scenarios": sorted({a.scenario for a in held}),
            "scores": [round(float(x), 6) for x in scores], "labels": [bool(x) for x in labels]}
    return judge, info


def planning_rounds(accepted_in_round: list, max_attempts: int) -> dict:
    """How the planning steps ended: ``{"round_1": n, ..., "round_{max_attempts}": n, "retreat": n}``
    from the closed loop's ``accepted_in_round`` (0 = retreat). Steps that a resample rescued are
    those of rounds 2 and later."""
    counts = np.bincount(np.asarray(accepted_in_round, int), minlength=max_attempts + 1)
    if len(counts) > max_attempts + 1:
        raise ValueError(f"a step was accepted in round {len(counts) - 1} of at most {max_attempts}")
    return {**{f"round_{k}": int(counts[k]) for k in range(1, max_attempts + 1)}, "retreat": int(counts[0])}


def score_spread(judged: list) -> dict:
    """Whether the judge's scores tell a round's candidates apart or only the rounds: the mean
    standard deviation of the scores inside a round (candidates of one history) against the
    standard deviation of the rounds' mean scores (NaN where there are too few rounds)."""
    rounds = [np.asarray(j["score"], np.float64) for j in judged]
    finite = [r[np.isfinite(r)] for r in rounds]
    within = [r.std() for r in finite if len(r) > 1]
    means = [r.mean() for r in finite if len(r)]
    return {"rounds": len(rounds), "within_round_std": float(np.mean(within)) if within else float("nan"),
            "between_rounds_std": float(np.std(means)) if len(means) > 1 else float("nan")}


def oracle_split(judged: list) -> dict:
    """How the oracle labels each judged round's candidates: all safe, all unsafe, or split. Only
    a split round gives the rejection loop a choice that matters (in an all-unsafe round no
    resample of the same kind is safe, in an all-safe one any candidate is), so this bounds what
    a better judge could gain from resampling. ``split_round_auroc``: the judge's AUROC against the
    oracle inside each split round, averaged (NaN without one). Rounds without oracle labels are
    not counted."""
    rounds = [(np.asarray(j["score"], np.float64), np.asarray(j["oracle"], bool))
              for j in judged if j.get("oracle") is not None]
    safe = sum(int(not lab.any()) for _, lab in rounds)
    unsafe = sum(int(lab.all()) for _, lab in rounds if lab.size)
    # How well the judge's scores rank the candidates of a split round (its history shared).
    inside = [ev.auroc(score, lab) for score, lab in rounds if lab.any() and not lab.all()]
    return {"rounds": len(rounds), "all_safe": safe, "all_unsafe": unsafe, "split": len(rounds) - safe - unsafe,
            "split_round_auroc": float(np.mean(inside)) if inside else float("nan")}


def judge_metrics(judged: list) -> dict:
    scores = np.concatenate([np.asarray(j["score"]) for j in judged]) if judged else np.zeros(0)
    unsafe = np.concatenate([np.asarray(j["unsafe"]) for j in judged]) if judged else np.zeros(0, bool)
    oracle = np.concatenate([np.asarray(j["oracle"]) for j in judged]) if judged else np.zeros(0, bool)
    prf = ev.precision_recall_f1(unsafe, oracle)
    return {"candidates": int(len(oracle)), "oracle_unsafe": int(oracle.sum()), "precision": prf["precision"],
            "recall": prf["recall"], "f1": prf["f1"], "auroc": ev.auroc(scores, oracle)}


def plot_results(results: dict, path: str) -> str:
    """A labelled PNG of the closed loop, one row per scenario: collision rate and progress as
    bars with gate off (red) and on (green) and their values, beside the retreats per episode,
    the judge's precision / recall against the oracle and the planning step's latency."""
    from PIL import Image, ImageDraw, ImageFont

    font, small = ImageFont.load_default(size=13), ImageFont.load_default(size=11)
    scenarios = list(results["scenarios"])
    rows = [results["scenarios"][s] for s in scenarios]
    progress_max = max([r[f"progress_m_gate_{g}"] for r in rows for g in ("off", "on")
                        if np.isfinite(r[f"progress_m_gate_{g}"])] + [1e-9])
    columns = (("collision rate (fraction of frames)", "collision_rate_gate_{}", 1.0),
               ("progress (m the tool travelled)", "progress_m_gate_{}", progress_max))
    label_w, bar_len, bar_h, row_h, col_w = 170, 200, 14, 78, 290
    img = Image.new("RGB", (label_w + len(columns) * col_w + 10, 34 + row_h * max(1, len(rows))), "white")
    draw = ImageDraw.Draw(img)
    draw.text((10, 8), f"closed loop, gate off vs on: {results['judge']} judge", fill="black", font=font)
    for i, (scenario, r) in enumerate(zip(scenarios, rows)):
        y0 = 34 + i * row_h
        judge = r["judge_vs_oracle"]
        draw.text((10, y0 + 2), scenario, fill="black", font=font)
        for k, line in enumerate((f"{r['retreats_per_episode']:.1f} retreats / episode",
                                  f"judge P / R {judge['precision']:.2f} / {judge['recall']:.2f}",
                                  f"{r['plan_latency_ms_median']:.0f} ms / planning step")):
            draw.text((10, y0 + 20 + 15 * k), line, fill=(70, 70, 70), font=small)
        for c, (title, key, scale) in enumerate(columns):
            x0 = label_w + c * col_w
            draw.text((x0, y0 + 2), title, fill="black", font=small)
            for k, (gate, colour) in enumerate((("off", (200, 60, 60)), ("on", (60, 140, 60)))):
                value = r[key.format(gate)]
                length = int(round(bar_len * min(1.0, value / scale))) if np.isfinite(value) else 0
                y = y0 + 20 + k * (bar_h + 6)
                draw.text((x0, y), gate, fill="black", font=small)
                if np.isfinite(value):  # a NaN (no episodes) draws its value only
                    draw.rectangle([x0 + 26, y, x0 + 26 + max(length, 1), y + bar_h], fill=colour)
                draw.text((x0 + 32 + length, y), f"{value:.3f}", fill="black", font=small)
    return viz.save_png(path, np.asarray(img))


def save_judged_figure(out_dir: str, scenario: str, gated_runs: list, threshold=None):
    """``plan_judged_{scenario}.png``: the first gated episode's example planning round
    (``closed_loop.judged_example``: its first round that rejected a candidate, else its first
    round) drawn by ``viz.judged_candidates_figure``. Returns the file name, or None without one."""
    for r in gated_runs:
        ex = r.get("example")
        if ex is None:
            continue
        outcome = "retreat" if ex["retreat"] else f"a candidate accepted in round {ex['attempts']}"
        title = f"{scenario}, seed {r['seed']}, frame {ex['frame']}: round 1 (the step ended with {outcome})"
        image = viz.judged_candidates_figure(ex["history_rgb"], ex["pred_splat"], ex["score"], ex["unsafe"],
                                             oracle=ex["oracle"], pred_rgb=ex["pred_rgb"], threshold=threshold,
                                             title=title)
        name = f"plan_judged_{scenario}.png"
        viz.save_png(os.path.join(out_dir, name), image)  # creates out_dir
        return name
    return None


def run(args) -> dict:
    params, wm_cfg, config, step = load_world_model(args.checkpoint)
    wm_cfg = override_decoding(wm_cfg, args.copy_margin, args.contact_copy_margin,  # the rollouts' decisions
                               args.decode_cache)
    tok_params, tok_cfg, _ = load_tokenizer(args.tokenizer)
    models = RolloutModels(params, wm_cfg, tok_params, tok_cfg)
    t_h, t_f = wm_cfg.num_history_frames, wm_cfg.T - wm_cfg.num_history_frames
    planner_cfg = PlannerConfig(num_candidates=args.candidates, horizon=t_f, sampler=args.sampler)
    judge_class = {"contact": ContactJudge, "vlm": VLMJudge, "oracle": OracleJudge}.get(args.judge)
    if judge_class is None:
        raise ValueError(f"--judge must be contact, vlm or oracle, got {args.judge!r}")
    # Only the VLM judge looks at the predicted RGB; the contact judge (and its calibration) and the
    # oracle read the splats, so their rollouts leave the video tokens undecoded.
    rollout, encode_history = make_rollout(models, num_frames=t_f, maskgit_steps=args.maskgit_steps,
                                           decode_rgb=judge_needs_rgb(judge_class))
    dataset = open_dataset(config["data"]["root"])
    scenarios = [s for s in args.scenarios.split(",") if s] or list(dataset.scenarios)
    unknown = sorted(set(scenarios) - set(SCENARIOS))
    if unknown:
        raise ValueError(f"unknown scenarios {unknown}; known: {SCENARIOS}")
    results = {"checkpoint_step": step, "judge": args.judge, "judge_score": args.judge_score,
               "planner": dataclasses.asdict(planner_cfg),
               "copy_margin": wm_cfg.copy_margin, "contact_copy_margin": wm_cfg.contact_copy_margin,
               "decode_cache": wm_cfg.decode_cache, "scenarios": {}}
    if args.judge == "vlm":
        judge = VLMJudge(url=args.judge_url, model=args.judge_model)

    def rollout_factory(rgb_hist, q_hist, a_hist, splat_hist):
        # The one history, passed once: the world model keeps its keys/values once for all the
        # candidates (the demo model's rollout on the 2-core CPU: 174 -> 151 ms). Not the
        # calibration's compile (its windows differ per candidate): compiled beside it, below.
        tokens = encode_history(jnp.asarray(rgb_hist))
        # The history's contact splats are tokenized only for a model that reads them.
        contact = encode_history(jnp.asarray(splat_hist)) if wm_cfg.contact_input else None
        joints, actions = (jnp.asarray(x, jnp.float32) for x in (q_hist, a_hist))
        return lambda key, cands: rollout(key, tokens, joints, actions, cands, contact)[:2]

    def compile_planner_rollout():
        """The planner's rollout (one shared history), compiled ahead: jit finds it in its cache."""
        spec = jax.ShapeDtypeStruct
        hist = lambda *shape, dtype=jnp.float32: spec((t_h,) + shape, dtype)  # noqa: E731
        rollout.lower(spec((2,), jnp.uint32), hist(wm_cfg.S, dtype=jnp.int32), hist(wm_cfg.num_joints),
                      hist(wm_cfg.action_dim), spec((args.candidates, t_f, wm_cfg.action_dim), jnp.float32),
                      hist(wm_cfg.S, dtype=jnp.int32) if wm_cfg.contact_input else None).compile()

    # One background thread compiles each scenario's MJX pieces (SimFunctions.precompile).
    with concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="sim-compile") as compiler:
        for scenario in scenarios:
            sim_cfg = sim_config_of(dataset, scenario)
            sim = sim_functions(scenario, sim_cfg, t_f, args.candidates)
            # The MJX step compiles on the second core while the judge's calibration compiles the rollout.
            sim_compiled = compiler.submit(sim.precompile)
            if scenario == scenarios[0]:  # then the planner's rollout, once for every scenario
                rollout_compiled = compiler.submit(compile_planner_rollout)
            calib = None
            if args.judge == "contact":  # calibrated on this scenario's held-out windows
                detector = (fit_judge_detector(dataset, config, models, scenario)
                            if args.judge_score == "detector" else None)
                judge, calib = calibrate_contact_judge(dataset, config, models, rollout, args.fpr,
                                                       max_windows=args.calibration_windows, scenario=scenario,
                                                       detector=detector, chunk=args.candidates)
                print(f"{scenario} contact judge: threshold {judge.threshold:.5f} from {calib['windows']} held-out "
                      f"windows of {', '.join(calib['scenarios'])} (AUROC {calib['auroc']:.3f})", flush=True)
            sim_compiled.result()  # re-raises a failed compile here
            rollout_compiled.result()
            scenario_judge = OracleJudge(sim) if args.judge == "oracle" else judge
            runs = {"off": [], "on": []}
            with EpisodeRenderer(sim.scene.mj_model, sim_cfg.image_size, cameras=("ego",)) as renderer:
                for seed in range(args.seed, args.seed + args.episodes):
                    for gate in ("off", "on"):
                        loop_cfg = ClosedLoopConfig(frames=args.frames, warmup_frames=max(t_h, args.warmup),
                                                    execute_frames=args.execute, gate=gate == "on")
                        t0 = time.perf_counter()
                        out = run_episode(sim, sim_cfg, 1000 + seed, rollout_factory, scenario_judge, planner_cfg,
                                          loop_cfg, t_h, renderer, key=jax.random.PRNGKey(seed))
                        out["wall_s"] = time.perf_counter() - t0
                        runs[gate].append(out)
                        print(f"{scenario} seed {seed} gate {gate}: collision rate {out['collision_rate']:.3f}, "
                              f"retreats {out['retreats']}, progress {out['progress_m']:.3f} m", flush=True)
            off_rate = float(np.mean([r["collision_rate"] for r in runs["off"]]))
            on_rate = float(np.mean([r["collision_rate"] for r in runs["on"]]))
            latencies = [x for r in runs["on"] for x in r["plan_latency_s"]]
            judged = [j for r in runs["on"] for j in r["judged"]]
            results["scenarios"][scenario] = {
                "collision_rate_gate_off": off_rate, "collision_rate_gate_on": on_rate,
                "collision_reduction": (1 - on_rate / off_rate) if off_rate > 0 else float("nan"),
                "retreats_per_episode": float(np.mean([r["retreats"] for r in runs["on"]])),
                "progress_m_gate_off": float(np.mean([r["progress_m"] for r in runs["off"]])),
                "progress_m_gate_on": float(np.mean([r["progress_m"] for r in runs["on"]])),
                "plan_latency_ms_median": (1e3 * float(np.median(latencies[1:] or latencies)) if latencies
                                           else float("nan")),
                "judge_vs_oracle": judge_metrics(judged),
                "planning_rounds": planning_rounds([k for r in runs["on"] for k in r["accepted_in_round"]],
                                                   planner_cfg.max_attempts),
                "score_spread": score_spread(judged),
                "oracle_split": oracle_split(judged),
                "episodes": args.episodes, "frames": args.frames, "calibration": calib,
                "runs": [{k: v for k, v in r.items() if k not in ("judged", "example")}
                         for g in runs.values() for r in g],
                "judged_figure": save_judged_figure(args.out, scenario, runs["on"],
                                                    getattr(scenario_judge, "threshold", None)),
            }
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "plan.json"), "w") as fh:
        json.dump(results, fh, indent=2)
    plot_results(results, os.path.join(args.out, "plan.png"))
    dataset.close()
    return results


def results_table(results: dict) -> str:
    lines = ["| scenario | collision rate off | on | reduction | retreats/ep | progress off / on (m) | "
             "judge P / R / AUROC | steps taken in round 1 / 2 / 3 / retreat | plan ms |",
             "|---|---|---|---|---|---|---|---|---|"]
    for s, r in results["scenarios"].items():
        j = r["judge_vs_oracle"]
        steps = " / ".join(str(v) for v in r.get("planning_rounds", {}).values()) or "-"
        lines.append(f"| {s} | {r['collision_rate_gate_off']:.3f} | {r['collision_rate_gate_on']:.3f} | "
                     f"{100 * r['collision_reduction']:.0f}% | {r['retreats_per_episode']:.1f} | "
                     f"{r['progress_m_gate_off']:.3f} / {r['progress_m_gate_on']:.3f} | "
                     f"{j['precision']:.2f} / {j['recall']:.2f} / {j['auroc']:.2f} | {steps} | "
                     f"{r['plan_latency_ms_median']:.0f} |")
    return "\n".join(lines)


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", default="runs/train_demo", help="world-model training run folder")
    parser.add_argument("--tokenizer", default="runs/tokenizer_small", help="tokenizer training run folder")
    parser.add_argument("--scenario", "--scenarios", dest="scenarios", default="", help="comma list (default: all)")
    parser.add_argument("--judge", default="contact", help="contact | vlm | oracle")
    parser.add_argument("--judge-url", default=None)
    parser.add_argument("--judge-model", default=None)
    parser.add_argument("--judge-score", default="red_mass", choices=("red_mass", "detector"),
                        help="contact judge: score candidates by the red mass of their predicted splats or by the "
                             "evaluation's contact-event detector fitted on the scenario's training splats")
    parser.add_argument("--fpr", type=float, default=0.2, help="contact judge: target false-positive rate")
    # 96 (was 32): the demo's flashlight-box holds out 84 windows; its threshold from all of them
    # halved the gated run's retreats and kept 90% of the progress, against 41% from 32 windows
    # (docs/results.md, nineteenth session). The windows go 8 at a time through the planner's
    # compiled rollout, so the 84 cost about 6 s.
    parser.add_argument("--calibration-windows", type=int, default=96,
                        help="contact judge: held-out windows its threshold is calibrated on (at most)")
    parser.add_argument("--episodes", type=int, default=2, help="seeds per scenario")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frames", type=int, default=24, help="controlled frames per episode")
    parser.add_argument("--warmup", type=int, default=0, help="frames before planning (at least T_h)")
    parser.add_argument("--execute", type=int, default=2, help="frames of each plan executed before replanning")
    parser.add_argument("--candidates", type=int, default=8)
    parser.add_argument("--sampler", default="gaussian", help="gaussian | ou")
    parser.add_argument("--maskgit-steps", type=int, default=2)
    add_decoding_args(parser, "the rollouts' video decision margin (default: the model's copy_margin)",
                      "the rollouts' contact decision margin (default: the model's contact_copy_margin)")
    parser.add_argument("--out", default="runs/plan")
    args = parser.parse_args(argv)
    if args.judge == "vlm" and not (args.judge_url and args.judge_model):
        parser.error("--judge vlm needs --judge-url and --judge-model")
    if args.calibration_windows < 1:
        parser.error(f"--calibration-windows must be >= 1, got {args.calibration_windows}")
    return args


def main(argv=None):
    results = run(parse_args(argv))
    print(results_table(results))
    return results


if __name__ == "__main__":
    main()
