"""What every stage shares: the `Detections` box container and ground truth, box geometry, the
tile grid, atomic files, defaults, errors. Imports nothing else of scope."""
