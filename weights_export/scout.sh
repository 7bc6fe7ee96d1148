#!/usr/bin/env bash
# Rebuilds weights_export/scout.json and scout.manifest.json (about 30 minutes on 2 CPU cores).
# Run from the repository root with the train and eval extras; its zooms fail in training with
# the shipped detector's recall by size (weights_export/vehicles.onnx).
#   pip install '.[train,eval]' && bash weights_export/scout.sh [work-folder]
set -euo pipefail
S=../shared/data/aerial-cars
W=${1:-runs/scout}
# every sequence fully labelled by construction (procedural) or labelled on its roads (DJI_0005)
# training data: procedural scenes at 1080p and 4K, fly-overs over four real drone frames
for seed in 1 2 3; do
  scope synth $W/train --seed $seed --frames 300 --no-video
done
for frame in 0041 0099 0147 0203; do
  scope synth $W/train --background $S/dji/DJI_0005/DJI_0005-$frame.jpg --labels $S/dji/DJI_0005/DJI_0005-$frame.txt --names $S/aerial.names --frames 300 --seed 1 --no-video
done
scope synth $W/train --seed 11 --frames 200 --size 3840x2160 --objects 300 --no-video
# validation (chooses the round and the look threshold): other seeds, another drone frame
scope synth $W/val --seed 5 --frames 300 --no-video
scope synth $W/val --background $S/dji/DJI_0005/DJI_0005-0118.jpg --labels $S/dji/DJI_0005/DJI_0005-0118.txt --names $S/aerial.names --frames 300 --seed 1 --no-video
scope synth $W/val --seed 15 --frames 200 --size 3840x2160 --objects 300 --no-video
# held out, a folder each (scope eval scores each folder's sequences together): other seeds,
# a frame of another drone video
for seed in 7 8; do
  scope synth $W/held/procedural-$seed --seed $seed --frames 300 --no-video
done
scope synth $W/held/procedural-17 --seed 17 --frames 200 --size 3840x2160 --objects 300 --no-video
scope synth $W/held/flyover-DJI-00760-00021-1 --background $S/dji/DJI-00760/DJI-00760-00021.jpg --labels $S/dji/DJI-00760/DJI-00760-00021.txt --names $S/aerial.names --frames 300 --seed 1 --no-video
# the shipped network is one fit (--members 1); the default averages five (README, Train a policy)
scope train --target scout --data $W/train --val $W/val --output $W/run --threads 1 --members 1
cp $W/run/scout.json weights_export/scout.json
# the budgets, per sequence (with the real KIT AIS sequence); then the default against the
# fixed schedules and ScopeNet on every held-out set, the real ones among them
scope eval $(printf -- "--data %s " $W/held/*) --data $S/kit-ais/MunichStreet02 --policy scout --budgets 0.05,0.1,0.25 -o $W/eval-held
evals=""
for d in $W/held/* $S/kit-ais/MunichStreet02 $S/kit-ais/MOS $S/dji/DJI-00760 ../shared/data/hit-uav/val; do
  n=$(basename $d); [ "$n" = val ] && n=HIT-UAV-val
  scope eval --data $d --policy scout --policy round-robin:4 --policy full-frame --policy scopenet --no-ideal-recall -o $W/default/$n
  evals="$evals --eval default-$n=$W/default/$n/eval.json"
done
python weights_export/manifest.py $W/run/scout.json weights_export/scout.json --script weights_export/scout.sh --eval budgets=$W/eval-held/eval.json $evals
