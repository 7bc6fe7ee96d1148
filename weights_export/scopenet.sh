#!/usr/bin/env bash
# Rebuilds weights_export/scopenet.onnx and scopenet.manifest.json (about 40 minutes on 2 CPU
# cores). Run from the repository root with the train and eval extras, after vehicles.sh: the
# policy's frozen trunk is the vehicle detector's training checkpoint.
#   pip install '.[train,eval]' && bash weights_export/scopenet.sh [work-folder] [vehicles-work-folder]
set -euo pipefail
S=../shared/data/aerial-cars
W=${1:-runs/scopenet}
TRUNK=${2:-runs/vehicles}/run/checkpoints/epoch-0030.pt
YOLOX=../shared/models/yolox_nano/yolox_nano.onnx
# training data: procedural scenes and fly-overs over real drone frames (labels complete enough
# to say which vehicles a zoom should catch; the drone stills label a third of their cars)
for seed in 1 2 3; do
  scope synth $W/train --seed $seed --frames 150 --no-video
done
for frame in 0018 0090 0147 0202; do
  scope synth $W/train --background $S/dji/DJI_0005/DJI_0005-$frame.jpg --labels $S/dji/DJI_0005/DJI_0005-$frame.txt --names $S/aerial.names --frames 150 --no-video
done
# held out: other seeds, fly-overs over stills the policy never saw
for seed in 7 8; do
  scope synth $W/hold --seed $seed --frames 150 --no-video
done
for still in DJI_0019 DJI_0020; do
  scope synth $W/hold --background $S/dji/stills/$still.JPG --labels $S/dji/stills/$still.txt --names $S/aerial.names --frames 150 --no-video
done
scope train --data $W/train --output $W/run --obs-size 640x360 --model D --trunk $TRUNK --perception-steps 600 --perception-lr 1e-3 --freeze-perception --imitation-updates 300 --updates 800 --checkpoint-every 100
# the shipped checkpoint is the one at the end of the imitation phase (see README.md)
scope export-onnx $W/run/checkpoints/update-0000300.pt -o weights_export/scopenet.onnx
scope eval --data $W/hold --detector ideal --policy scopenet --policy round-robin:4 --containment 0.5,1.0 -o $W/eval-ideal
scope eval --data $W/hold --detector $YOLOX --classes car,truck,bus --conf 0.05 --policy tiles --policy round-robin:4 --policy scopenet --no-ideal-recall -o $W/eval-yolox
python weights_export/manifest.py $W/run/checkpoints/update-0000300.pt weights_export/scopenet.onnx --script weights_export/scopenet.sh --eval ideal=$W/eval-ideal/eval.json --eval yolox=$W/eval-yolox/eval.json
