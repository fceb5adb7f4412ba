#!/usr/bin/env bash
# Generalisation beyond the simulator the network was trained on.
#
# Trains LTS-NET on four simulated parking lots that differ in seed, size, sensor and voxel size,
# then scores places no lot resembles: two city streets of the second, independent scene
# generator (`lts simulate --street`: other layout, other object shapes, 8 cm voxels), and, when
# LTS_REAL_DATA points at ../shared/data/real, the five real SemanticKITTI frames (movable classes
# against the rest) and the Argoverse 2 sweep (its `dynamic` truth), each as a single recording
# with `lts predict --input`. One network is trained per seed of SEEDS; every place is scored by
# each and by their ensemble (`lts predict --model A,B,C`: the mean of their scores), and the
# script prints ROC AUC and mIoU at the training maps' threshold (the ensemble: the models' mean).
#
#   LTS=target/release/lts pipelines/generalise.sh [OUT]
#
# CONFIG is a network configuration file (default models/demo-augmented.toml), its `seed` line
# replaced per seed; TRAIN_SESSIONS the sessions of every lot trained on (default s00); SEEDS the
# training seeds (default "1 2 3"). OUT defaults to generalise-out; its lake and models are kept
# between runs (a model folder that exists is not trained again).
set -euo pipefail

LTS=${LTS:-lts}
CONFIG=${CONFIG:-$(dirname "$0")/models/demo-augmented.toml}
TRAIN_SESSIONS=${TRAIN_SESSIONS:-s00}
SEEDS=${SEEDS:-1 2 3}
OUT=${1:-generalise-out}
export LTS_LAKE="$OUT/lake"
mkdir -p "$OUT"

# site seed voxel sensor size
LOTS=(
  "lot-hdl32 1 0.05 hdl32 small"
  "lot-large 5 0.05 hdl32 large"
  "lot-os64 3 0.08 os64 small"
  "lot-vlp16 4 0.10 vlp16 small"
)

site_done() { [[ $("$LTS" --quiet sessions --site "$1" 2>/dev/null | grep -c ',label$') -eq 4 ]]; }

for entry in "${LOTS[@]}"; do
  read -r site seed voxel sensor size <<<"$entry"
  if site_done "$site"; then continue; fi
  sim="$OUT/sim/$site"
  small=()
  [[ $size == small ]] && small=(--small)
  "$LTS" --quiet simulate --out "$sim" --seed "$seed" --sessions 4 --format ply --no-images \
    --sensor "$sensor" "${small[@]}"
  for k in 0 1 2 3; do
    "$LTS" --quiet ingest --site "$site" --session "s0$k" --voxel "$voxel" "$sim/s0$k.ply"
  done
  "$LTS" --quiet prep --site "$site"
  "$LTS" --quiet register --site "$site"
  # One decay for the four lots (lts label would choose it from each lot's spacing): the network
  # is trained on all four, so their labels must mean the same distance.
  "$LTS" --quiet label --site "$site" --lambda 5
done

sites=$(printf '%s\n' "${LOTS[@]}" | cut -d' ' -f1 | paste -sd,)
models=()
for seed in $SEEDS; do
  model="$OUT/model-seed$seed"
  if [[ ! -f $model/weights.safetensors ]]; then
    config="$OUT/config-seed$seed.${CONFIG##*.}"
    sed "s/^seed = .*/seed = $seed/" "$CONFIG" >"$config"
    "$LTS" train --site "$sites" --sessions "$TRAIN_SESSIONS" --config "$config" --out "$model"
  fi
  models+=("$model")
done
ensemble=$(IFS=,; echo "${models[*]}")

threshold_of() { sed -n 's/.*"threshold": *\([0-9.e-]*\).*/\1/p' "$1/model.json" | head -1; }

score() { # name truth prediction threshold
  printf '%-22s %-14s ' "$1" "$(basename "$3" .pred.ply)"
  "$LTS" eval --truth "$2" --pred "$3" --threshold "$4" | grep -E 'ROC AUC|mIoU' | paste -sd' '
}

score_all() { # name truth predict-args...
  local name=$1 truth=$2
  shift 2
  local sum=0
  for model in "${models[@]}"; do
    "$LTS" --quiet predict --model "$model" "$@" --out "$OUT/scores/$name.$(basename "$model").pred.ply" >/dev/null
    score "$name" "$truth" "$OUT/scores/$name.$(basename "$model").pred.ply" "$(threshold_of "$model")"
    sum=$(awk -v a="$sum" -v b="$(threshold_of "$model")" 'BEGIN { print a + b }')
  done
  if ((${#models[@]} > 1)); then
    "$LTS" --quiet predict --model "$ensemble" "$@" --out "$OUT/scores/$name.ensemble.pred.ply" >/dev/null
    score "$name" "$truth" "$OUT/scores/$name.ensemble.pred.ply" \
      "$(awk -v a="$sum" -v n="${#models[@]}" 'BEGIN { print a / n }')"
  fi
}

mkdir -p "$OUT/scores"
for seed in 1 2; do
  street="$OUT/sim/street$seed"
  [[ -f $street/s00.ply ]] || "$LTS" --quiet simulate --street --out "$street" --seed "$seed" \
    --sessions 1 --format ply --no-images
  if ! "$LTS" --quiet sessions --site "street$seed" 2>/dev/null | grep -q s00; then
    "$LTS" --quiet ingest --site "street$seed" --session s00 --voxel 0.08 "$street/s00.ply"
    "$LTS" --quiet prep --site "street$seed"
  fi
  score_all "street$seed" "$street/s00.truth.ply" --site "street$seed" --session s00
done

if [[ -n ${LTS_REAL_DATA:-} ]]; then
  python3 "$(dirname "$0")/real_truth.py" "$LTS_REAL_DATA" "$OUT/real"
  for truth in "$OUT"/real/*.truth.ply; do
    name=$(basename "$truth" .truth.ply)
    score_all "$name" "$truth" --input "$(cat "$OUT/real/$name.source")"
  done
fi
