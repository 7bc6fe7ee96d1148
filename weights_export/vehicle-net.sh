#!/usr/bin/env bash
# Rebuilds weights_export/vehicle-net.pt and vehicle-net.manifest.json from ../shared/data: the
# compact detector trained from scratch (`--arch vehicle-net`), whose weights are the frozen trunk
# of ScopeNet model D (the shipped policy's). Its ONNX export stays in the work folder: the
# shipped detector is vehicles.onnx (vehicles.sh). About 50 minutes on 2 CPU cores; from the
# repository root with the train and eval extras:
#   pip install '.[train,eval]' && bash weights_export/vehicle-net.sh [work-folder]
# The data and its split: detector-data.sh.
set -euo pipefail
S=../shared/data
W=${1:-runs/vehicle-net}
source "$(dirname "$0")/detector-data.sh"
scope train --target detector --arch vehicle-net --data $W/data --data $W/train --val $W/val --output $W/run --epochs 32 --steps-per-epoch 100
scope export-onnx $W/run/checkpoints/best.pt -o $W/vehicle-net.onnx --weights weights_export/vehicle-net.pt
python benchmarks/bench_detector.py --model $W/vehicle-net.onnx --json $W/bench.json
python weights_export/manifest.py $W/run/checkpoints/best.pt $W/vehicle-net.onnx --weights weights_export/vehicle-net.pt \
  --output weights_export/vehicle-net.manifest.json --bench $W/bench.json --script weights_export/vehicle-net.sh
