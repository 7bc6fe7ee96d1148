#!/usr/bin/env bash
# Rebuilds weights_export/scopenet.onnx and scopenet.manifest.json (about 40 minutes on 2 CPU
# cores). Run from the repository root with the train and eval extras, after vehicle-net.sh: the
# policy's frozen trunk is the compact detector's (vehicle-net.pt), and its zooms fail in
# training with that detector's recall by size (its export, runs/vehicle-net/vehicle-net.onnx).
#   pip install '.[train,eval]' && bash weights_export/scopenet.sh [work-folder]
set -euo pipefail
S=../shared/data/aerial-cars
W=${1:-runs/scopenet}
YOLOX=../shared/models/yolox_nano/yolox_nano.onnx
# training data: procedural scenes and fly-overs over real drone frames (labels complete enough
# to say which vehicles a zoom should catch; the drone stills label a third of their cars)
for seed in 1 2 3; do
  scope synth $W/train --seed $seed --frames 150 --no-video
done
for frame in 0018 0090 0147 0202; do
  scope synth $W/train --background $S/dji/DJI_0005/DJI_0005-$frame.jpg --labels $S/dji/DJI_0005/DJI_0005-$frame.txt --names $S/aerial.names --frames 150 --no-video
done
# validation (chooses the checkpoint): another seed, fly-overs over two other DJI_0005 frames
scope synth $W/val --seed 4 --frames 150 --no-video
for frame in 0118 0176; do
  scope synth $W/val --background $S/dji/DJI_0005/DJI_0005-$frame.jpg --labels $S/dji/DJI_0005/DJI_0005-$frame.txt --names $S/aerial.names --frames 150 --no-video
done
# held out: other seeds, fly-overs over stills the policy never saw
for seed in 7 8; do
  scope synth $W/hold --seed $seed --frames 150 --no-video
done
for still in DJI_0019 DJI_0020; do
  scope synth $W/hold --background $S/dji/stills/$still.JPG --labels $S/dji/stills/$still.txt --names $S/aerial.names --frames 150 --no-video
done
# the defaults are the shipped recipe (model D, 640x360, perception warm start, imitation, A2C)
scope train --data $W/train --val $W/val --output $W/run --trunk weights_export/vehicle-net.pt --zoom-recall runs/vehicle-net/vehicle-net.onnx
scope export-onnx $W/run/checkpoints/best.pt -o weights_export/scopenet.onnx
scope eval --data $W/hold --detector ideal --policy scopenet --policy round-robin:4 --containment 0.5,1.0 -o $W/eval-ideal
scope eval --data $W/hold --detector $YOLOX --classes car,truck,bus --conf 0.05 --policy tiles --policy round-robin:4 --policy scopenet --no-ideal-recall -o $W/eval-yolox
scope eval --data $W/hold --data ../shared/data/aerial-cars/kit-ais/MunichStreet02 --policy full-frame --policy tiles --policy round-robin:4 --policy scopenet --no-ideal-recall -o $W/eval-shipped
python weights_export/manifest.py $W/run/checkpoints/best.pt weights_export/scopenet.onnx --script weights_export/scopenet.sh --eval ideal=$W/eval-ideal/eval.json --eval yolox=$W/eval-yolox/eval.json --eval shipped=$W/eval-shipped/eval.json
