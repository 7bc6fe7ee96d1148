#!/usr/bin/env bash
# Rebuilds weights_export/vehicles.onnx and vehicles.manifest.json from ../shared/data: YOLOX-Nano
# fine-tuned from its COCO weights (../shared/models/yolox_nano, Apache-2.0) into one `vehicle`
# class, in two stages (about 105 minutes on 2 CPU cores): 24 epochs on 320 px views, then on to
# epoch 30 from the first stage's best (epoch 22) on 512 px views zoomed up to 4x, so that vehicles up to
# about 500 px are seen whole (3x zooms of held-out frames: AP@0.5 0.72 after the first stage,
# 0.80 after the second). Run from the repository root with the train and eval extras:
#   pip install '.[train,eval]' && bash weights_export/vehicles.sh [work-folder]
# A first stage stopped midway goes on with RESUME=<work-folder>/run/checkpoints/epoch-NNNN.pt.
# The data and its split: detector-data.sh.
set -euo pipefail
S=../shared/data
W=${1:-runs/vehicles}
source "$(dirname "$0")/detector-data.sh"
scope train --target detector --arch yolox-nano --pretrained ../shared/models/yolox_nano/yolox_nano.onnx --classes vehicle \
  --data $W/data --data $W/train --val $W/val --output $W/run --epochs 24 --steps-per-epoch 150 --batch 16 --lr 1e-3 \
  --rotate 0.5 --oblique 0.25 ${RESUME:+--resume $RESUME}
scope train --target detector --arch yolox-nano --pretrained ../shared/models/yolox_nano/yolox_nano.onnx --classes vehicle \
  --data $W/data --data $W/train --val $W/val --output $W/run-large --epochs 30 --steps-per-epoch 150 --batch 8 --view 512 \
  --lr 1e-3 --rotate 0.5 --oblique 0.3 --scale-max 4 --resume $W/run/checkpoints/best.pt
scope export-onnx $W/run-large/checkpoints/best.pt -o weights_export/vehicles.onnx
# beside it in the same run: the compact detector, where vehicle-net.sh has made it, and COCO YOLOX-Nano
B=runs/vehicle-net/vehicle-net.onnx
python benchmarks/bench_detector.py $([ -f $B ] && echo --baseline $B) --json $W/bench.json
python weights_export/manifest.py $W/run-large/checkpoints/best.pt weights_export/vehicles.onnx --bench $W/bench.json --script weights_export/vehicles.sh
