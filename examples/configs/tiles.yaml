# SAHI baseline: every tile of every frame, merged; best recall, highest cost.
policy: tiles
grid: 2x3
overlap: 0.1
# With a COCO detector (--detector yolox_nano.onnx), keep its vehicle classes:
# classes: [car, truck, bus]
