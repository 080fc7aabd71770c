#!/usr/bin/env bash
# The prepared GPU benchmark (docs/performance.md, "GPU"): one run of `moedrive bench --device cuda` on the paper
# configuration, with the card's name recorded next to the figures.
#
#   scripts/gpu_bench.sh [extra moedrive bench options, e.g. --compile or --workers 12]
#
# Needs moedrive installed with its CUDA torch (`make install`); no network (no weights are downloaded).
# Writes $OUT/gpu.txt (nvidia-smi), $OUT/gpu.json (table + targets) and $OUT/gpu.md (the Markdown table).
# About 3-4 minutes on one H100 (most of it writing the generated 1600x900 clips); LIMIT caps it (seconds).
set -euo pipefail
OUT=${OUT:-gpu-bench}
PY=${PY:-.venv/bin/python}
LIMIT=${LIMIT:-540}
mkdir -p "$OUT"
if command -v nvidia-smi >/dev/null; then
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
fi
"$PY" -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda, torch.cuda.is_available())"
timeout "$LIMIT" "$PY" -m moedrive.cli.main bench --device cuda --out "$OUT/gpu.json" --markdown "$OUT/gpu.md" "$@"
