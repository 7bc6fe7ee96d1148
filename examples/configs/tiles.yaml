# SAHI baseline: every tile of every frame, merged; best recall, highest cost.
policy: tiles
grid: 2x3
overlap: 0.1
classes: [car, truck, bus]
conf: 0.25
