#!/usr/bin/env bash
# The GPU check in one command (bench/README.md, "The GPU check"): what sqs does on one CUDA GPU, as JSON lines.
#
#   bash bench/gpu_check.sh --prepare      # here, with a package index: the wheels the GPU machine lacks -> .whl/
#   bash bench/gpu_check.sh                # there, from the repository root, .whl/ beside it: about 8 minutes
#   bash bench/gpu_check.sh --cpu-dry-run  # anywhere: every part on CPU at tiny sizes (tests/test_gpu_check.py)
#
# Writes into $OUT (default ./out/gpu_check): summary.jsonl (every figure, one JSON object a line, "part" first),
# pytest.log and pytest.xml (the GPU tests), gsplat_build.log, and one <part>.log per part. Each part runs in its
# own process under its own time limit: one that fails or runs out of time writes an "error" line and the rest
# go on. The whole run stays under TOTAL_S (480 s) plus what the last part may take.
set -uo pipefail
cd "$(dirname "$0")/.."
mode=run
case "${1:-}" in
  --prepare) mode=prepare ;;
  --cpu-dry-run) mode=dry ;;
  "") ;;
  *) echo "usage: bash bench/gpu_check.sh [--prepare | --cpu-dry-run]" >&2; exit 2 ;;
esac

# What the GPU image (Python 3.12, torch 2.11 + CUDA 13, torchvision 0.26, pytest, pyarrow, OpenCV, numpy,
# jaxtyping, rich, ninja, pyyaml) lacks for sqs's model, data and GPU tests: zarr 3 and its own needs, simplejpeg,
# gsplat. Exact versions: two versions of one package stop the offline install.
WHEELS=(zarr==3.1.6 numcodecs==0.16.6 donfig==0.8.1.post1 google-crc32c==1.9.1 simplejpeg==1.9.0 gsplat==1.5.3)
WHEEL_DIR=.whl

if [[ $mode == prepare ]]; then
  mkdir -p "$WHEEL_DIR"
  grep -qx '/.whl/' .git/info/exclude 2>/dev/null || echo '/.whl/' >> .git/info/exclude
  python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d "$WHEEL_DIR" "${WHEELS[@]}" || exit 1
  ls -l "$WHEEL_DIR"; du -sh "$WHEEL_DIR"
  echo "gpu_check: wheels ready in $WHEEL_DIR; carry it with the working tree and run: bash bench/gpu_check.sh"
  exit 0
fi

OUT="${OUT:-out/gpu_check}"
mkdir -p "$OUT"
SUMMARY="$OUT/summary.jsonl"
: > "$SUMMARY"
export PYTHONUNBUFFERED=1 PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" SQS_GPU_REPORT="$SUMMARY"
START=$(date +%s)
TOTAL_S=480
note() { python3 -c 'import json,sys; print(json.dumps(dict(a.split("=",1) for a in sys.argv[1:])))' "$@" >> "$SUMMARY"; }

if [[ $mode == run ]]; then
  if compgen -G "$WHEEL_DIR/*.whl" > /dev/null; then
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/sqs-site \
      "$WHEEL_DIR"/*.whl > "$OUT/pip.log" 2>&1 || note part=install error="pip install of $WHEEL_DIR failed (pip.log)"
    export PYTHONPATH="$PYTHONPATH:/tmp/sqs-site"
  else
    note part=install error="no $WHEEL_DIR/*.whl: run bash bench/gpu_check.sh --prepare where pip reaches an index"
  fi
  nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader > "$OUT/nvidia-smi.txt" 2>&1
  # gsplat's CUDA extension compiles in the background (minutes, under sqs's per-node build lock) while the rest
  # runs; the parts that need it wait on the same lock.
  export MAX_JOBS=12 TORCH_CUDA_ARCH_LIST="${TORCH_CUDA_ARCH_LIST:-9.0}"
  timeout 420 python3 bench/gpu_check.py gsplat-build --out "$SUMMARY" > "$OUT/gsplat_build.log" 2>&1 &
  BUILD_PID=$!
  DRY=()
else
  DRY=(--cpu-dry-run)
fi

# part NAME LIMIT_S ARGS...: one part under its own limit, cut to what is left of TOTAL_S (at least 30 s).
part() {
  local name=$1 limit=$2; shift 2
  local left=$(( TOTAL_S - ($(date +%s) - START) ))
  (( left < 30 )) && left=30
  (( limit > left )) && limit=$left
  local t0=$(date +%s)
  timeout "$limit" "$@" > "$OUT/$name.log" 2>&1
  local rc=$?
  note part="$name" rc="$rc" seconds="$(( $(date +%s) - t0 ))" limit_s="$limit"
  (( rc == 124 )) && note part="$name" error="ran out of its ${limit} s"
  return 0
}

part env 60 python3 bench/gpu_check.py env --out "$SUMMARY" "${DRY[@]}"
if [[ $mode == run ]]; then
  # The GPU tests: the fused DCN against the torch path, mixed precision, the CUDA-kernel dispatch checks, the
  # one step of every preset in fp32 / bf16 / fp16 (figures into summary.jsonl). The renderer parity test waits
  # for the gsplat build: its figures come from the parity part below, after the build.
  part pytest 300 python3 -m pytest -q -p no:cacheprovider -o addopts="" --junitxml="$OUT/pytest.xml" \
    -k "not backends_agree" tests/test_deform_conv.py tests/test_mixed_precision.py tests/test_gpu.py
  python3 - "$OUT/pytest.xml" >> "$SUMMARY" <<'PY'
import json, sys, xml.etree.ElementTree as ET
try:
    root = ET.parse(sys.argv[1]).getroot()
    suite = root if root.tag == "testsuite" else root.find("testsuite")
    failed = [c.get("classname", "") + "::" + c.get("name", "") for c in suite.iter("testcase")
              if c.find("failure") is not None or c.find("error") is not None]
    print(json.dumps({"part": "pytest_summary", **{k: int(suite.get(k, 0)) for k in ("tests", "failures", "errors",
                      "skipped")}, "failed": failed}))
except Exception as exc:  # no xml: pytest did not finish
    print(json.dumps({"part": "pytest_summary", "error": f"{type(exc).__name__}: {exc}"}))
PY
  part dcn 60 python3 bench/gpu_check.py dcn --out "$SUMMARY"
  part pretrain_timing_torch 120 python3 bench/gpu_check.py pretrain-timing --backends torch --out "$SUMMARY"
  wait "$BUILD_PID" 2> /dev/null
  part parity 60 python3 bench/gpu_check.py parity --out "$SUMMARY"
  part pretrain_timing_gsplat 90 python3 bench/gpu_check.py pretrain-timing --backends gsplat --out "$SUMMARY"
else
  part dcn 120 python3 bench/gpu_check.py dcn --out "$SUMMARY" "${DRY[@]}"
  part steps 300 python3 bench/gpu_check.py steps --precisions fp32,fp16 --out "$SUMMARY" "${DRY[@]}"
  part pretrain_timing 300 python3 bench/gpu_check.py pretrain-timing --steps 0 --out "$SUMMARY" "${DRY[@]}"
  part parity 120 python3 bench/gpu_check.py parity --out "$SUMMARY" "${DRY[@]}"
fi
note part=done seconds="$(( $(date +%s) - START ))"
echo "gpu_check: $(wc -l < "$SUMMARY") lines in $SUMMARY"
cat "$SUMMARY"
