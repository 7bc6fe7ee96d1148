# SAHI baseline: every tile of every frame, merged; best recall, highest cost.
policy: tiles
grid: auto  # native tiles of about the detector's input (2x3 on 1080p); or ROWSxCOLS
overlap: 0.1
# With a COCO detector (--detector yolox_nano.onnx), keep its vehicle classes:
# classes: [car, truck, bus]
