# No scope: the whole frame downsampled to the detector input, every frame.
policy: full-frame
# With a COCO detector (--detector yolox_nano.onnx), keep its vehicle classes:
# classes: [car, truck, bus]
