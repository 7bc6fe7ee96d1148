# The learned policy (the default): on each frame, skip or zoom into one tile.
# Without policy-model, the shipped one; policy-model names your own ScopeNet ONNX file
# (see docs/scopenet-onnx.md).
policy: scopenet
# With a COCO detector (--detector yolox_nano.onnx), keep its vehicle classes:
# classes: [car, truck, bus]
