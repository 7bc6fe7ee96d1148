"""Frame sources: videos and image folders, decoded to BGR frames."""
