#!/usr/bin/env bash
# The GPU table of issue 16 in one run (sized for under 8 minutes on one H100):
# config c at 64x1024, batch 1 and 32, float32 and bfloat16, 1/2/4/8 steps, compile times,
# and the same run's PyTorch twin (benchmarks/torch_twin.py) where torch is importable.
#
#   benchmarks/gpu.sh [--smoke] [OUT_DIR]
#
# OUT_DIR (default: $OUT, else ./gpu-results) receives gpu.md (the tables, markdown), one
# .json and one .log per stage. Installs nothing (GPU machines are often offline): it needs a
# Python (PYTHON, default python3) with jax and its CUDA plugin, flax, optax and numpy; the
# repository is put on PYTHONPATH, so no `pip install -e .` is needed. A jax that sees no GPU
# is reported in gpu.md and the script exits with status 3 instead of timing the CPU.
# --smoke: a micro network on whatever device jax has (the CPU too), to test this script.
set -uo pipefail

smoke=0
out="${OUT:-}"
for arg in "$@"; do
  case "$arg" in
    --smoke) smoke=1 ;;
    -h|--help) sed -n '2,16p' "$0"; exit 0 ;;
    -*) echo "gpu.sh: unknown option $arg" >&2; exit 2 ;;
    *) out="$arg" ;;
  esac
done
out="${out:-gpu-results}"
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
mkdir -p "$out" && out="$(cd "$out" && pwd)"
PY="${PYTHON:-python3}"
export PYTHONPATH="$repo${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
cd "$repo" || exit 2
md="$out/gpu.md"
start=$SECONDS

# ---- what this machine has ------------------------------------------------------------------
"$PY" - >"$out/env.txt" 2>&1 <<'EOF'
import importlib, platform
print(f"python {platform.python_version()}")
for name in ("jax", "jaxlib", "flax", "optax", "numpy", "torch"):
    try:
        print(f"{name} {importlib.import_module(name).__version__}")
    except Exception as exc:  # a missing optional package is reported, not fatal here
        print(f"{name} MISSING ({type(exc).__name__}: {exc})")
try:
    import jax
    print(f"jax backend {jax.default_backend()}; devices {jax.devices()}")
except Exception as exc:
    print(f"jax backend NONE ({exc})")
try:
    import torch
    print(f"torch cuda {torch.cuda.is_available()}" + (f" ({torch.cuda.get_device_name(0)})" if torch.cuda.is_available() else ""))
except Exception:
    pass
EOF
gpu_name="$(nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader 2>/dev/null | head -1)"
backend="$(sed -n 's/^jax backend \([a-zA-Z]*\).*/\1/p' "$out/env.txt")"
{
  echo "# GPU benchmark ($(date -u +%Y-%m-%dT%H:%MZ))"
  echo
  echo "Command: \`benchmarks/gpu.sh$([ $smoke = 1 ] && echo ' --smoke')\`; GPU: ${gpu_name:-none found by nvidia-smi}."
  echo
  echo '```'
  cat "$out/env.txt"
  echo '```'
} >"$md"
for need in jax flax optax numpy; do
  if grep -q "^$need MISSING" "$out/env.txt"; then
    echo -e "\n**Not run:** $need is not importable with $PY (this script installs nothing)." >>"$md"
    cat "$md"; exit 3
  fi
done
if [ "$backend" != "gpu" ] && [ "$backend" != "cuda" ] && [ $smoke = 0 ]; then
  {
    echo
    echo "**Not run: jax has no GPU backend here** (backend: ${backend:-none}). A CPU-only jax would time the"
    echo "CPU under a GPU heading, so nothing was timed. The GPU build of jax (jax[cuda12], or jax with"
    echo "jax-cuda13-plugin / jax-cuda13-pjrt) must already be installed for $PY; this script installs nothing."
  } >>"$md"
  cat "$md"; exit 3
fi

# ---- the stages -------------------------------------------------------------------------------
if [ $smoke = 1 ]; then
  "$PY" - "$out/smoke_config.json" <<'EOF' || exit 2
import dataclasses, json, sys
from lidarup_jax.model.config import ImageSpec, ModelConfig, config_to_dict, load_config
cfg = dataclasses.replace(load_config("c"), name="smoke", image=ImageSpec(height=16, width=64),
                          model=ModelConfig(base_channels=8, channel_multipliers=(1, 2), num_res_blocks=1,
                                            attention_levels=(False, True), num_groups=4, num_heads=2))
json.dump(config_to_dict(cfg), open(sys.argv[1], "w"))
EOF
  common=(--config "$out/smoke_config.json")
  steps=(1 2); batches=(1 2); repeats=2; limit=(300 240 300)
  common+=(--peak-sizes 256 512)
else
  common=(--config c)
  steps=(1 2 4 8); batches=(1 32); repeats=10; limit=(200 130 110)
fi

failed=0
stage() {  # stage NAME SECONDS ARGS...: one benchmarks.speed run, its markdown appended to gpu.md
  local name="$1" secs="$2"; shift 2
  echo "== $name (limit ${secs} s)"
  timeout "$secs" "$PY" -m benchmarks.speed "${common[@]}" "$@" --markdown "$out/$name.md" --json "$out/$name.json" \
    >"$out/$name.log" 2>&1
  local rc=$?
  echo >>"$md"
  if [ $rc = 0 ] && [ -s "$out/$name.md" ]; then
    sed 's/^# /## /' "$out/$name.md" >>"$md"
  else
    failed=1
    { echo "## $name: failed (exit $rc$([ $rc = 124 ] && echo ', over its time limit')); end of its log:"
      echo '```'; tail -n 25 "$out/$name.log"; echo '```'; } >>"$md"
  fi
}

stage sampling_float32 "${limit[0]}" --dtype float32 --steps "${steps[@]}" --batch "${batches[@]}" --repeats $repeats --no-repaint
stage sampling_bfloat16 "${limit[1]}" --dtype bfloat16 --steps "${steps[@]}" --batch "${batches[@]}" --repeats $repeats \
  --no-repaint --no-compile-check
if grep -q "^torch [0-9]" "$out/env.txt"; then
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.45 stage torch_twin "${limit[2]}" --compare-torch --batch 1 --repeats $repeats
else
  echo -e "\n(torch is not importable here: no PyTorch twin ratio.)" >>"$md"
fi
echo -e "\nTotal wall time of gpu.sh: $((SECONDS - start)) s." >>"$md"
cat "$md"
exit $failed
