#!/usr/bin/env bash
# The CUDA path, checked in one run on a GPU machine (docs/benchmarks.md, "CUDA").
#
#   bash benchmarks/gpu_check.sh prepare DIR   # here, on any machine with colmask installed
#   bash benchmarks/gpu_check.sh run DIR       # on the GPU machine, from the repository root
#
# With the device tool: prepare into an ignored folder of the checkout (out/gpu: /out/ is in
# .gitignore), carry it, and run `bash benchmarks/gpu_check.sh run out/gpu`.
#
# prepare: synthesises crane-easy and writes two undistorted workspaces from its true model
# (DIR/crane-640: 8 frames at 640x360; DIR/crane-1882: 4 frames at 1882x1056) with the
# ground-truth masks, so that the GPU machine needs neither pycolmap nor the renderer.
# run: the gpu-marked tests, then `colmask mvs --preset paper` on each workspace on CUDA
# and on the CPU (the machine's own cores), printing seconds per image, peak RSS and the GPU
# peak memory from mvs_report.json, and the depth agreement of CUDA with CPU. Everything is
# bounded to fit in 10 minutes; the figures also land in DIR/gpu_check.json.
set -euo pipefail

mode=${1:?usage: gpu_check.sh prepare|run DIR}
dir=${2:?usage: gpu_check.sh prepare|run DIR}
here=$(cd "$(dirname "$0")/.." && pwd)
export PYTHONPATH="$here${PYTHONPATH:+:$PYTHONPATH}" COLMASK_PROGRESS=0 PYTHONUNBUFFERED=1
py=${PYTHON:-python3}

if [[ $mode == prepare ]]; then
    "$py" - "$dir" <<'EOF'
import shutil, sys
from pathlib import Path

sys.path.insert(0, "benchmarks")
from bench_mvs import workspace  # noqa: E402

from colmask.synth import generate

out = Path(sys.argv[1])
for tag, size, frames in (("crane-640", (640, 360), 8), ("crane-1882", (1882, 1056), 4)):
    seq = out / f"{tag}-sequence"
    if not (seq / "gt" / "meta.json").is_file():
        generate(seq, preset="crane-easy", seed=0, frames=frames, size=size, overwrite=True)
    ws = workspace(seq, out / tag)
    if not (ws / "masks").is_dir():
        shutil.copytree(seq / "gt" / "masks", ws / "masks")
    shutil.rmtree(seq)  # only the workspace travels
    print(f"{ws}: {len(list((ws / 'images').iterdir()))} images")
EOF
    exit 0
fi
[[ $mode == run ]] || { echo "gpu_check.sh: unknown mode $mode (prepare or run)" >&2; exit 2; }

nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
"$py" -c "import torch; print('torch', torch.__version__, 'cuda', torch.cuda.is_available(), torch.cuda.get_device_name(0) if torch.cuda.is_available() else '')"

echo "== gpu-marked tests"
timeout 180 "$py" -m pytest -q -m gpu -p no:cacheprovider tests/test_patchmatch.py \
    tests/test_external_backends.py || echo "gpu tests: FAILED (exit $?)"

run_mvs() {  # workspace device label [preset]
    local ws=$1 device=$2 out=$dir/runs/$3 preset=${4:-paper}
    rm -rf "$out"; mkdir -p "$out"
    cp -r "$ws/images" "$ws/sparse" "$out/"
    local start end
    start=$(date +%s.%N)
    timeout 240 "$py" -m colmask mvs "$out" --masks "$ws/masks" --preset "$preset" \
        --device "$device" > "$out/mvs.log" 2>&1 || { echo "$3: FAILED"; tail -5 "$out/mvs.log"; return 0; }
    end=$(date +%s.%N)
    "$py" - "$out" "$3" "$start" "$end" <<'EOF'
import json, sys
from pathlib import Path
out, label, start, end = Path(sys.argv[1]), sys.argv[2], float(sys.argv[3]), float(sys.argv[4])
r = json.loads((out / "mvs_report.json").read_text())
row = {"run": label, "wall_s": round(end - start, 1), "s_per_image": r["seconds_per_image"],
       "peak_rss_mib": r.get("peak_rss_mib"), "gpu_peak_mib": r.get("gpu_peak_mib"),
       "jobs": r.get("jobs"), "kernel": r.get("kernel")}
print(json.dumps(row))
with open(out.parent.parent / "gpu_check.jsonl", "a") as f:
    f.write(json.dumps(row) + "\n")
EOF
}

rm -f "$dir/gpu_check.jsonl"
echo "== colmask mvs --preset paper (and default on CUDA at 1882x1056)"
run_mvs "$dir/crane-640" cuda cuda-640
run_mvs "$dir/crane-640" cpu cpu-640
run_mvs "$dir/crane-1882" cuda cuda-1882
run_mvs "$dir/crane-1882" cpu cpu-1882
run_mvs "$dir/crane-1882" cuda cuda-1882-default default

echo "== CUDA against CPU, geometric depth"
"$py" - "$dir" <<'EOF'
import sys
from pathlib import Path

import numpy as np

from colmask.io.depth_maps import read_array

runs = Path(sys.argv[1]) / "runs"
for size in ("640", "1882"):
    a, b = runs / f"cuda-{size}", runs / f"cpu-{size}"
    maps = sorted((b / "stereo" / "depth_maps").glob("*.geometric.bin"))
    for m in maps:
        other = a / "stereo" / "depth_maps" / m.name
        if not other.is_file():
            print(f"{size} {m.name}: no CUDA map")
            continue
        za, zb = read_array(other), read_array(m)
        both = (za > 0) & (zb > 0)
        rel = np.abs(za[both] - zb[both]) / zb[both]
        print(f"{size} {m.name}: valid cuda {np.mean(za > 0):.3f} cpu {np.mean(zb > 0):.3f}, "
              f"median rel. diff {np.median(rel):.4f}, within 1 % {np.mean(rel < 0.01):.3f}")
EOF
cp "$dir/gpu_check.jsonl" "${OUT:-$dir}/" 2>/dev/null || true
