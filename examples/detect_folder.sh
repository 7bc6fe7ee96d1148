#!/usr/bin/env bash
# Track vehicles in every mp4 under a folder; rerunning resumes where it stopped.
# usage: examples/detect_folder.sh FOOTAGE_DIR OUT_DIR DETECTOR.onnx [extra scope detect options]
set -euo pipefail
footage=${1:?footage folder} out=${2:?output folder} detector=${3:?ONNX detector}
shift 3
find "$footage" -name '*.mp4' | scope detect - -o "$out" --skip-existing \
  --config "$(dirname "$0")/configs/round-robin.yaml" --detector "$detector" "$@" > "$out.jsonl"
echo "per-input results: $out.jsonl" >&2
