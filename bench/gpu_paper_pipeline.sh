#!/usr/bin/env bash
# The whole pipeline at the paper's sizes on a device machine, time-boxed: data (256x256, 400-frame
# episodes, RGB rendered through EGL) -> paper tokenizer -> token files -> paper world model ->
# both evaluations. A device machine starts bare and nothing but $OUT comes back, so the results
# are the JSON/PNG files, not the weights (files over 16 MB do not come back).
#
#   bash bench/gpu_paper_pipeline.sh "$OUT"          # on the device, carrying .whl and .gl
#
# STAGES [data,tok,tok_eval,tokens,wm,wm_eval]: which stages this call runs, in that order. Every
# stage keeps its output in WORK, so a later call on the same warm machine (WORK inside the
# ignored runs/, which the device keeps between calls; a machine stays warm ~30 s) takes up where
# this one stopped: one stage can have more than one call's 600 s. The data stage is skipped when
# WORK already has archives (else it starts WORK afresh); "tok" resumes a tokenizer it finds
# there and trains TOK_S more seconds; "wm" likewise resumes the world model.
# Results are copied into $OUT after every stage, so a call killed at its limit still returns them:
# results.json, pipeline.log and the PNGs, seven files at most (a call returns eight).
#
# Environment (defaults in brackets): BUDGET_S, this call's seconds [540]; TOK_S / WM_S training
# seconds [what the data stage leaves of the budget, less RESERVE_S (100) for the evaluations
# and token files, split 55/45 between the two when both run, all of it to the one that runs];
# TOK_RESUME_S: the tokenizer's seconds when WORK already has one (0: do not train it further);
# EPISODES per scenario [8], PER_ARCHIVE [2], DATA_CONFIG [paper], TOK_CONFIG [paper],
# WM_CONFIG [paper], SCENARIOS [all four], DATA_COMPRESSION [stored], WORK [/tmp/pipeline], TOK_SET / WM_SET (extra
# space-separated key=value overrides of the two trainers).
# A CPU dry run of the same steps at demo sizes (387 s on the 2-core CPU; with BUDGET_S=420 and
# two scenarios, 376 s):
#   DATA_CONFIG=demo TOK_CONFIG=small WM_CONFIG=demo TOK_S=40 WM_S=40 EPISODES=4 \
#     bash bench/gpu_paper_pipeline.sh runs/pipeline_dry
# A stage that fails is reported and the later ones that need it are skipped; what exists is copied.
set -u
out=${1:?output folder}
mkdir -p "$out"
out=$(cd "$out" && pwd)
work=${WORK:-/tmp/pipeline}
episodes=${EPISODES:-8}; per_archive=${PER_ARCHIVE:-2}
budget=${BUDGET_S:-540}
data_cfg=${DATA_CONFIG:-paper}; tok_cfg=${TOK_CONFIG:-paper}; wm_cfg=${WM_CONFIG:-paper}
# Stored, not deflated: WORK is scratch on a 64 GB disk (48 paper episodes ~11 GB), and every later
# stage reads the frames back (the reader maps stored members instead of inflating them).
compression=${DATA_COMPRESSION:-stored}
stages=",${STAGES:-data,tok,tok_eval,tokens,wm,wm_eval},"
for s in ${stages//,/ }; do
  case "$s" in data|tok|tok_eval|tokens|wm|wm_eval) ;; *) echo "unknown stage $s in STAGES" >&2; exit 2;; esac
done
want() { [[ "$stages" == *",$1,"* ]]; }
holdout=$(( (episodes + per_archive - 1) / per_archive ))  # hold out the last archive of each scenario
export PYTHONPATH=${PYTHONPATH:-.} PYTHONUNBUFFERED=1 MUJOCO_GL=${MUJOCO_GL:-egl}
# JAX's persistent compilation cache beside WORK (it survives the data stage's fresh WORK): a stage
# resumed by a later call on the same machine, e.g. the tokenizer's train step, loads its
# executables instead of compiling them again.
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-${work%/}.jax_cache}
log="$out/pipeline.log"; : > "$log"
stage() { echo "### $(date +%T) $1" | tee -a "$log"; }
tok_set=(); for kv in ${TOK_SET:-}; do tok_set+=(--set "$kv"); done
wm_set=(); for kv in ${WM_SET:-}; do wm_set+=(--set "$kv"); done

collect() {  # what exists so far into $out, in few files (at most 8 come back from a call): results.json
  # (data summary, both trainers' metrics and summaries, both evaluations), the tokenizer's
  # reconstruction PNG and one rollout PNG per scenario; pipeline.log is the eighth.
  python3 - "$work" "$out/results.json" <<'EOF' 2>/dev/null
import json, pathlib, sys, zipfile
work, result = pathlib.Path(sys.argv[1]), {}
def read_json(path):
    return json.loads(path.read_text()) if path.exists() else None
def read_jsonl(path):
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else None
data = {}
for z in sorted((work / "data").glob("*.zip")):
    with zipfile.ZipFile(z) as f:
        names = [n for n in f.namelist() if n.endswith("metadata.json")]
        data[z.name] = {"bytes": z.stat().st_size, **({"metadata": json.loads(f.read(names[0]))} if names else {})}
result["data"] = data or None
result["tokenizer_metrics"] = read_jsonl(work / "tok" / "metrics.jsonl")
result["tokenizer_eval"] = read_json(work / "tok_eval" / "eval_dataset.json")
result["world_model_summary"] = read_json(work / "wm" / "summary.json")
result["world_model_metrics"] = read_jsonl(work / "wm" / "metrics.jsonl")
result["world_model_eval"] = read_json(work / "wm_eval" / "eval.json")
json.dump(result, open(sys.argv[2], "w"), indent=1)
EOF
  cp "$work"/tok_eval/*.png "$out/" 2>/dev/null
  [ -d "$work/wm_eval" ] && find "$work/wm_eval" -maxdepth 1 -name '*_rollout.png' -size -12M -exec cp {} "$out/" \; 2>/dev/null
}

source bench/gpu_env.sh
setup_egl
install_wheels
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name --format=csv,noheader | tee -a "$log"
echo "stages: ${stages:1:-1}" | tee -a "$log"
t0=$(date +%s)
if ls "$work"/data/*.zip >/dev/null 2>&1; then
  echo "reusing $(ls "$work"/data/*.zip | wc -l) archives in $work" | tee -a "$log"
elif want data; then
  rm -rf "$work"; mkdir -p "$work"
  scen=(); [ -n "${SCENARIOS:-}" ] && scen=(--scenarios "$SCENARIOS")
  stage "data: $data_cfg, $episodes episodes per scenario, $per_archive per archive"
  python3 -m data_gen --config "$data_cfg" --out "$work/data" "${scen[@]}" --set episodes_per_scenario="$episodes" \
    --set episodes_per_archive="$per_archive" --set batch_size="$episodes" --set compression="$compression" 2>&1 \
    | grep -v -i warp | tail -12 | tee -a "$log"
  echo "data seconds: $(( $(date +%s) - t0 ))" | tee -a "$log"
  collect
fi
if ! ls "$work"/data/*.zip >/dev/null 2>&1; then
  stage "no data in $work (the data stage failed or was not asked for): stopping"; collect; exit 0
fi

train_tok=0
if want tok; then
  train_tok=1
  [ -d "$work/tok/checkpoints" ] && [ "${TOK_RESUME_S:-}" = 0 ] && train_tok=0
fi
left=$(( budget - ($(date +%s) - t0) - ${RESERVE_S:-100} ))
if [ "$train_tok" = 1 ] && want wm; then tok_def=$(( left * 55 / 100 )); wm_def=$(( left * 45 / 100 ))
else tok_def=$left; wm_def=$left; fi
tok_s=${TOK_S:-$tok_def}; wm_s=${WM_S:-$wm_def}
[ -d "$work/tok/checkpoints" ] && [ -n "${TOK_RESUME_S:-}" ] && tok_s=$TOK_RESUME_S
[ "$tok_s" -lt 30 ] && tok_s=30; [ "$wm_s" -lt 30 ] && wm_s=30

if [ "$train_tok" = 1 ]; then
  t1=$(date +%s)
  resume=(); [ -d "$work/tok/checkpoints" ] && resume=(--resume)
  stage "tokenizer: $tok_cfg for ${tok_s}s ${resume[*]}"
  python3 -m experiments.train_tokenizer --config "$tok_cfg" --out "$work/tok" --set data.source=dataset \
    --set data.root="$work/data" --set data.holdout_every="$holdout" --set train.time_limit_s="$tok_s" \
    "${tok_set[@]}" "${resume[@]}" 2>&1 | tail -4 | tee -a "$log"
  echo "tokenizer seconds: $(( $(date +%s) - t1 ))" | tee -a "$log"
  collect
fi
if want tok_eval && [ -d "$work/tok/checkpoints" ]; then
  stage "tokenizer evaluation (held-out archives)"
  python3 -m experiments.eval_tokenizer --run "$work/tok" --dataset "$work/data" --holdout-every "$holdout" \
    --num 256 --out "$work/tok_eval" 2>&1 | tail -8 | tee -a "$log"
  collect
fi
if want tokens && [ -d "$work/tok/checkpoints" ]; then
  stage "token files"
  python3 -m experiments.make_tokens --data "$work/data" --tokenizer "$work/tok" --force 2>&1 | tail -3 | tee -a "$log"
fi
if want wm; then
  t2=$(date +%s)
  resume=(); [ -d "$work/wm/checkpoints" ] && resume=(--resume)
  stage "world model: $wm_cfg for ${wm_s}s ${resume[*]}"
  python3 -m experiments.train --config "$wm_cfg" --out "$work/wm" --set data.root="$work/data" \
    --set data.holdout_every="$holdout" --set train.time_limit_s="$wm_s" "${wm_set[@]}" "${resume[@]}" 2>&1 \
    | tail -3 | tee -a "$log"
  echo "world model seconds: $(( $(date +%s) - t2 ))" | tee -a "$log"
  collect
fi
if want wm_eval && [ -d "$work/wm" ]; then
  stage "world-model evaluation"
  python3 -m experiments.eval --checkpoint "$work/wm" --tokenizer "$work/tok" --out "$work/wm_eval" 2>&1 \
    | tail -30 | tee -a "$log"
fi
stage "done in $(( $(date +%s) - t0 ))s; copying results"
collect
ls "$out"
exit 0
