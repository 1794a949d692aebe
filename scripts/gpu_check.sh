#!/usr/bin/env bash
# The GPU check of the paper-size path, in one run of under 10 minutes on one H100 (docs/model.md, "On a GPU").
#
#   bash scripts/gpu_check.sh [OUT.json]        # default: runs/gpu_check.json
#
# Uses the machine's own python3 with a CUDA build of PyTorch (it never installs torch); installs this project
# without dependencies, and what the machine lacks of requirements.lock (diffusers, among others) from wheels in
# ./wheels when that folder exists, else from the package index. Then, each step bounded by `timeout`:
#   1. the internvl2_5_4b preset at full size, random weights, bfloat16, on the GPU (benchmarks/full_size.py):
#      a reflecting CollabPolicy.step and one on a cached reflection (DDIM 10 steps, 448 px), stage-1 and stage-2
#      AdamW steps/s at batch 8 with the peak GPU memory;
#   2. the tiny preset's training throughput per stage on the GPU (benchmarks/train.py's samples/s, 1 process);
# and writes everything into one JSON file. A failed step is recorded with its exit code, and the rest still runs.
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
OUT="${1:-runs/gpu_check.json}"
TMP="$(mktemp -d)"
trap 'rm -rf "$TMP"' EXIT
mkdir -p "$(dirname "$OUT")"
PY="${PYTHON:-python3}"
say() { echo "gpu_check: $*" >&2; }

"$PY" -c "import torch; assert torch.cuda.is_available(), 'no CUDA device'; print(torch.cuda.get_device_name(0))" \
  || { say "needs a CUDA build of PyTorch that sees a GPU"; exit 2; }

# setup: this project (no deps: torch stays the machine's), then what is missing of the lock file
"$PY" -m pip install -q --no-deps -e . >&2 || { say "pip install -e . failed"; exit 2; }
missing=$("$PY" - <<'EOF'
import importlib.metadata as md, re
need = [l.split("==")[0].strip() for l in open("requirements.lock") if re.match(r"^[A-Za-z0-9_.-]+==", l)]
skip = {"torch", "mani_skill", "mani-skill", "sapien"}  # the GPU check runs no simulator
out = []
for name in need:
    if name.lower() in skip:
        continue
    try:
        md.version(name)
    except md.PackageNotFoundError:
        out.append(name)
print(" ".join(out))
EOF
)
if [[ -n "$missing" ]]; then
  say "installing what the machine lacks: $missing"
  if [[ -d wheels ]]; then
    "$PY" -m pip install -q --no-index --find-links wheels $missing >&2 || say "some wheels are missing"
  else
    "$PY" -m pip install -q $missing >&2 || say "could not install: $missing"
  fi
fi

run_step() {  # name, timeout seconds, command...
  local name="$1" limit="$2"; shift 2
  say "$name: $*"
  local start=$SECONDS
  timeout "$limit" "$@" > "$TMP/$name.log" 2>&1
  local rc=$?
  echo "{\"rc\": $rc, \"seconds\": $((SECONDS - start))}" > "$TMP/$name.status"
  tail -n 5 "$TMP/$name.log" >&2
}

run_step full_size 360 "$PY" benchmarks/full_size.py --device cuda --dtype bfloat16 --batch-size 8 \
  --train-steps 3 --out "$TMP/full_size.json"
run_step tiny_train 150 "$PY" benchmarks/train.py --procs 1 --steps 20 --batch-size 16 --json "$TMP/tiny_train.json"

"$PY" - "$TMP" "$OUT" <<'EOF'
import json, pathlib, sys, platform
tmp, out = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
import torch
report = {"device": torch.cuda.get_device_name(0), "torch": torch.__version__, "python": platform.python_version()}
for name in ("full_size", "tiny_train"):
    entry = json.loads((tmp / f"{name}.status").read_text())
    result = tmp / f"{name}.json"
    entry["result"] = json.loads(result.read_text()) if result.is_file() else None
    entry["log_tail"] = (tmp / f"{name}.log").read_text()[-2000:]
    report[name] = entry
out.write_text(json.dumps(report, indent=2))
print(f"gpu_check: wrote {out}")
EOF
