# SAHI + tracker: all tiles every 5th frame, the tracker carries objects in between.
policy: interval:5
# With a COCO detector (--detector yolox_nano.onnx), keep its vehicle classes:
# classes: [car, truck, bus]
