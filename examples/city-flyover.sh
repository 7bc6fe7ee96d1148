#!/usr/bin/env bash
# Rebuilds examples/city-flyover.mp4: a simulated fly-over (the camera panning from a parking lot
# across a main road, climbing and descending a little) over a real 4K top-down drone image of
# the DRIFT dataset (CC BY 4.0, see examples/ATTRIBUTION); its vehicles are the image's own.
# 1920x1080, 10 s at 24 fps, H.264. Run from the repository root, with ../shared beside it:
#   bash examples/city-flyover.sh [work-folder] [clip]
set -euo pipefail
W=${1:-$(mktemp -d)}
OUT=${2:-examples/city-flyover.mp4}
scope synth "$W" --background ../shared/data/drift-sites/SiteB.jpg --name city-flyover --seed 8 \
  --frames 240 --fps 24 --crf 26 --preset slow
cp "$W/city-flyover.mp4" "$OUT"
