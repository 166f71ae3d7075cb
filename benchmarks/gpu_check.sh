#!/usr/bin/env bash
# The checks a CUDA default needs, in one go, on a machine with a GPU:
#   1. the test suite's CUDA checks (tests marked `cuda`): compiled equals eager on CUDA, with and without CUDA
#      graphs, and save/load across devices;
#   2. the step-time benchmark on CUDA (SB3 SAC against MeSO's eager and compiled steps, same process).
# Everything goes to one file, benchmarks/results/gpu_check/<UTC time>-<GPU>.txt (or under the folder given as
# the first argument). Without a CUDA GPU it writes nothing and exits with status 3.
#
#   bash benchmarks/gpu_check.sh                # the repository's .venv (README's commands), else `python`
#   PYTHON=/path/to/python bash benchmarks/gpu_check.sh
set -uo pipefail
cd "$(dirname "$0")/.."
default_python=python
[ -x .venv/bin/python ] && default_python=.venv/bin/python
python=${PYTHON:-$default_python}
out_dir=${1:-benchmarks/results/gpu_check}

gpu=$("$python" -c "import torch; print(torch.cuda.get_device_name(0) if torch.cuda.is_available() else '')") || exit 1
if [ -z "$gpu" ]; then
    echo "gpu_check: no CUDA GPU on this machine (torch.cuda.is_available() is False): nothing to check, nothing written"
    exit 3
fi

mkdir -p "$out_dir"
out="$out_dir/$(date -u +%Y%m%dT%H%M%SZ)-$(echo "$gpu" | tr -c 'A-Za-z0-9\n' '_').txt"
{
    echo "# benchmarks/gpu_check.sh, $(date -u +%Y-%m-%dT%H:%M:%SZ), commit $(git rev-parse --short HEAD 2>/dev/null || echo unknown)"
    "$python" -c "import torch, sb3_meso; print('GPU:', torch.cuda.get_device_name(0), '| torch', torch.__version__, '| CUDA', torch.version.cuda, '| sb3-meso', sb3_meso.__version__)"
    echo
    echo "## 1. tests marked cuda"
    "$python" -m pytest -m cuda -p no:cacheprovider -v tests/test_cuda.py 2>&1
    echo "pytest exit status: $?"
    echo
    echo "## 2. step time on CUDA (batch 256 and 1024, HalfCheetah-v5 and Humanoid-v5 sizes)"
    "$python" benchmarks/step_time.py --device cuda --envs HalfCheetah-v5 Humanoid-v5 --batch-sizes 256 1024 \
        --variants "SB3 SAC" "MeSO (ensemble, eager)" "MeSO (ensemble, compiled)" 2>&1
    echo "step_time exit status: $?"
} | tee "$out"
echo "gpu_check: wrote $out"
