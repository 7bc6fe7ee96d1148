# The learned policy: on each frame, skip or zoom into one tile.
# policy-model names a ScopeNet ONNX file (see docs/scopenet-onnx.md), or pass --policy-model.
policy: scopenet
classes: [car, truck, bus]
