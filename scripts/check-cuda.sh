#!/usr/bin/env bash
# The CUDA path's checks, on a GPU host with a CUDA 13 driver (R580 or
# newer), from what scripts/build-cuda.sh packed into .cuda-check/ (no Rust
# or CUDA toolkit needed there; CONTRIBUTING.md, "The CUDA path"):
#
#   1. the optimizer's unit tests, the CUDA ones included (--ignored): ops,
#      Adam, Polyak, every MLP algorithm's generations, DQN-ME's stacked
#      offspring and CCQD's generation on conv policies on the GPU against
#      the CPU's, and TF32 off unless asked for;
#   2. the generation bench with BENCH_DEVICE (default cuda): CCQD's and
#      PGA-ME's generation on the GPU beside the CPU, in one run, over
#      BENCH_GENERATIONS rounds (default 1 here, to fit a short lease).
#
#   scripts/check-cuda.sh [DIR]    DIR: the packed folder (default .cuda-check)
#
# cuBLAS, cuRAND, NVRTC and the CUDA runtime (13) are the host's: a CUDA 13
# install, or NVIDIA's wheels under a Python's site-packages (PyTorch's).
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
if [ $# -gt 0 ]; then
  dir=$1
elif [ -x "$here/optimizer-tests" ]; then
  dir=$here # the copy packed beside the binaries
else
  dir=$here/../.cuda-check
fi
[ -x "$dir/optimizer-tests" ] || { echo "check-cuda: no packed build in $dir (run scripts/build-cuda.sh)" >&2; exit 1; }
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
if [ "$(ldconfig -p | grep -c 'libcublas\.so\.13' || true)" = 0 ]; then
  # Every folder of a CUDA install or of NVIDIA's wheels that holds libraries.
  libdirs=$(
    {
      ls -d /usr/local/cuda*/lib64 /usr/local/cuda*/targets/x86_64-linux/lib 2>/dev/null || true
      python3 -c 'import glob, os, site
for s in site.getsitepackages() + [site.getusersitepackages()]:
    print("\n".join(glob.glob(os.path.join(s, "nvidia", "**", "lib"), recursive=True)))' 2>/dev/null || true
    } | sort -u | paste -sd: -
  )
  if [ -n "$libdirs" ]; then
    export LD_LIBRARY_PATH="${libdirs}${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
  fi
fi
missing=$(ldd "$dir/optimizer-tests" | grep 'not found' || true)
if [ -n "$missing" ]; then
  echo "check-cuda: libraries not found (LD_LIBRARY_PATH=${LD_LIBRARY_PATH:-}):" >&2
  echo "$missing" >&2
  exit 1
fi
# Each part runs whatever the one before it did; the exit status is 1 if any failed.
status=0
echo "== 1. unit tests, the CUDA ones included"
# One thread: the TF32 test flips candle's process-wide setting.
"$dir/optimizer-tests" --include-ignored --test-threads 1 cuda_tests 2>&1 || status=1
"$dir/optimizer-tests" --test-threads "$(nproc)" -q 2>&1 || status=1
echo "== 2. generation bench, ${BENCH_DEVICE:=cuda} beside the CPU"
BENCH_DEVICE=$BENCH_DEVICE BENCH_GENERATIONS=${BENCH_GENERATIONS:-1} "$dir/generation-bench" --bench 2>&1 || status=1
exit $status
