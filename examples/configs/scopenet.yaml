# The learned policy: on each frame, skip or zoom into one tile.
# policy-model names a ScopeNet ONNX file (see docs/scopenet-onnx.md), or pass --policy-model.
policy: scopenet
# With a COCO detector (--detector yolox_nano.onnx), keep its vehicle classes:
# classes: [car, truck, bus]
