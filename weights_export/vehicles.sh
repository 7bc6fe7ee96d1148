#!/usr/bin/env bash
# Rebuilds weights_export/vehicles.onnx and vehicles.manifest.json from ../shared/data/aerial-cars
# (about 30 minutes on 2 CPU cores). Run from the repository root with the train and eval extras:
#   pip install '.[train,eval]' && bash weights_export/vehicles.sh [work-folder]
set -euo pipefail
S=../shared/data/aerial-cars
W=${1:-runs/vehicles}
for seed in 1 2 3; do
  scope synth $W/data --seed $seed --frames 150 --no-video
done
for still in DJI_0010 DJI_0012; do
  scope synth $W/data --background $S/dji/stills/$still.JPG --labels $S/dji/stills/$still.txt --names $S/aerial.names --frames 150 --no-video
done
scope train --target detector --data $W/data --data $S/kit-ais/MOS --data $S/dji/DJI_0005 --output $W/run --epochs 30 --steps-per-epoch 100
scope export-onnx $W/run/checkpoints/epoch-0030.pt -o weights_export/vehicles.onnx
python benchmarks/bench_detector.py --json $W/bench.json
python weights_export/manifest.py $W/run/checkpoints/epoch-0030.pt weights_export/vehicles.onnx --bench $W/bench.json --script weights_export/vehicles.sh
