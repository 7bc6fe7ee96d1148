# No scope: the whole frame downsampled to the detector input, every frame.
policy: full-frame
classes: [car, truck, bus]
