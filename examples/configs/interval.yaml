# SAHI + tracker: all tiles every 5th frame, the tracker carries objects in between.
policy: interval:5
classes: [car, truck, bus]
