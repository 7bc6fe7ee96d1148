"""The tracker (track identity and lifecycle) and the motion models that move tracks between detections."""
