#!/usr/bin/env bash
# Track vehicles in every mp4 under a folder; rerunning resumes where it stopped.
# usage: examples/detect_folder.sh FOOTAGE_DIR OUT_DIR [extra scope detect options, e.g. --detector model.onnx]
set -euo pipefail
footage=${1:?footage folder} out=${2:?output folder}
shift 2
find "$footage" -name '*.mp4' | scope detect - -o "$out" --skip-existing \
  --config "$(dirname "$0")/configs/scopenet.yaml" "$@" > "$out.jsonl"
echo "per-input results: $out.jsonl" >&2
