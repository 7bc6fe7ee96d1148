"""Frame sources: videos and image folders, decoded to BGR frames, and thermal palettes read back as grey."""
