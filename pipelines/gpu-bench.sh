#!/usr/bin/env bash
# Trains a few batches of the `paper` network (and `small`) on the first CUDA GPU and prints
# submaps/s, with the same measurement on the CPU beside it: for whenever a machine with a GPU
# and nvcc is at hand. The development machines of lts have neither, so this path is built and
# run only here, by hand; nothing in CI exercises it.
#
#   bash pipelines/gpu-bench.sh            # paper and small, 6 batches each
#   BATCHES=20 CONFIGS=paper bash pipelines/gpu-bench.sh
set -euo pipefail
cd "$(dirname "$0")/.."

BATCHES=${BATCHES:-6}
CONFIGS=${CONFIGS:-paper,small}
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$HOME/.cache/lts-target}

if ! command -v nvcc >/dev/null; then
  echo "gpu-bench: nvcc is not on PATH: Candle's CUDA backend (feature lts-model/cuda) cannot be built here" >&2
  exit 1
fi
if command -v nvidia-smi >/dev/null; then
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
fi

cargo build --release --locked -p lts-cli --features lts-model/cuda
LTS=$CARGO_TARGET_DIR/release/lts

echo "== GPU"
"$LTS" bench model --device cuda --config "$CONFIGS" --batches "$BATCHES"
echo "== CPU ($(nproc) cores), the same build"
"$LTS" bench model --device cpu --config "$CONFIGS" --batches "$BATCHES"
