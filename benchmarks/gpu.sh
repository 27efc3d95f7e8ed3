#!/usr/bin/env bash
# One short GPU check (a few minutes on one GPU): collect pixel demonstrations, train the `paper` preset
# on them for a few hundred steps with the batches drawn in the loop and by DataLoader workers, then
# print training samples/s, chunk latency at batch 1 and 16 (DDPM-100 and DDIM-10), and the same figures
# for the Diffusion-Policy-transformer-shaped reference (benchmarks/bench_gpu.py). It needs nothing but
# this checkout and its Python environment; everything it writes goes under --out.
#
#   benchmarks/gpu.sh [--out DIR] [--steps N] [--workers N] [--tiny]
#
# --tiny: two demonstrations, four training steps at batch 4, each figure timed once and chunks at batch 1
# and 2: a smoke test that runs on a CPU in a few minutes (its numbers mean nothing).
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(dirname "$here")"
out="" steps=300 workers=4 tiny=0
while [[ $# -gt 0 ]]; do
  case "$1" in
    --out) out="$2"; shift 2 ;;
    --steps) steps="$2"; shift 2 ;;
    --workers) workers="$2"; shift 2 ;;
    --tiny) tiny=1; shift ;;
    -h|--help) sed -n '2,11p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "gpu.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
episodes=10 batch=64
if [[ $tiny == 1 ]]; then
  episodes=2 steps=4 batch=4 workers=1
fi
out="${out:-$(mktemp -d "${TMPDIR:-/tmp}/icadapt-gpu.XXXXXX")}"
mkdir -p "$out"

python="${PYTHON:-}"
if [[ -z $python ]]; then
  if [[ -x $root/.venv/bin/python ]]; then python="$root/.venv/bin/python"; else python="python3"; fi
fi
export PYTHONPATH="$root/src${PYTHONPATH:+:$PYTHONPATH}"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
icadapt() { "$python" -m icadapt.cli "$@"; }

echo "== $("$python" -c 'import torch; print(torch.cuda.get_device_name() if torch.cuda.is_available() else "no GPU: the CPU")'), into $out"
start=$SECONDS
data="$out/demos.hdf5"
if [[ ! -f $data ]]; then
  icadapt collect --task metaworld/pick-place-v3 --obs-mode pixels --episodes "$episodes" --out "$data" --no-progress
fi
echo "== collected, $(( SECONDS - start )) s"
runs=()
for w in 0 "$workers"; do
  run="$out/paper-pixels-w$w"
  rm -rf "$run"
  # The paper's recipe: its history encoding (pixels carry no state changes for the estimator to read).
  icadapt train --data "$data" --out "$run" --preset paper --history 1 --history-encoding actions \
    --compensation learned --steps "$steps" --batch-size "$batch" --num-workers "$w" \
    --log-every "$(( steps >= 100 ? 50 : 1 ))" --checkpoint-every "$steps" --normalizer-windows 2000 --no-progress
  runs+=("$run")
  echo "== trained with --num-workers $w, $(( SECONDS - start )) s"
done
"$python" "$here/bench_gpu.py" --data "$data" --runs "${runs[@]}" --out "$out/gpu.json" $([[ $tiny == 1 ]] && echo --tiny)
echo "== $(( SECONDS - start )) s"
