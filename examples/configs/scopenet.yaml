# The learned policy (the default): on each frame, skip or zoom into one tile.
# Without policy-model, the shipped one; policy-model names your own ScopeNet ONNX file
# (see docs/scopenet-onnx.md).
policy: scopenet  # scopenet:0.65 looks more often, scopenet:0.35 less (the skip threshold)
# The floor: any tile unvisited for this many frames is looked at; 0 runs the policy alone.
# Default: 4 frames per tile of the grid (24 on 1080p's 2x3, 96 on 4K's 4x6).
# max-look-gap: 48
# With a COCO detector (--detector yolox_nano.onnx), keep its vehicle classes:
# classes: [car, truck, bus]
