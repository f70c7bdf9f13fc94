#!/usr/bin/env bash
# One-shot accelerator benchmark (issues 21, 33), at most 9 minutes on one H100 (the record is written after each
# part, so a cut-off run keeps what it measured):
#   bash benchmarks/gpu.sh            # CUDA: float32 and bfloat16, the decoders per VLA at batch 1, the 7B
#                                     # pass-cost curve at batch 1, 16 and 64, then the decoders at batch 16
#   bash benchmarks/gpu.sh cpu --dtypes float32 --seven-b-layers 1 --blocks 1,2 --rounds 1 --repeats 1   # a dry run
# Needs torch, transformers and accelerate in $PYTHON (default python3); the shipped VLA checkpoints also need
# lerobot (without it their records say "skipped" and the 7B curve still runs). Records go to $OUT (the device
# tool's return folder) or benchmarks/results, named after the device.
set -euo pipefail
cd "$(dirname "$0")/.."
device="${1:-cuda}"
shift || true
export HF_HUB_OFFLINE=1 PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
out_dir="${OUT:-benchmarks/results}"
mkdir -p "$out_dir"
"${PYTHON:-python3}" -c "import torch, transformers; print('torch', torch.__version__, 'transformers', transformers.__version__, 'cuda', torch.cuda.is_available())"
timeout 540 "${PYTHON:-python3}" -m pdvla_generate.cli bench gpu --device "$device" --out "$out_dir/gpu_${device}.json" "$@"
