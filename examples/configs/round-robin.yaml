# One tile per key-frame, a key-frame every 4th frame (the thesis's key-frame ratio).
policy: round-robin:4
grid: auto  # native tiles of about the detector's input (2x3 on 1080p); or ROWSxCOLS
tracker: flow
# With a COCO detector (--detector yolox_nano.onnx), keep its vehicle classes:
# classes: [car, truck, bus]
