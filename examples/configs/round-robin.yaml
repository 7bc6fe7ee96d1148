# One tile per key-frame, a key-frame every 4th frame (the thesis's key-frame ratio).
policy: round-robin:4
grid: 2x3
tracker: flow
# With a COCO detector (--detector yolox_nano.onnx), keep its vehicle classes:
# classes: [car, truck, bus]
