"""Policies: on each frame, skip or the tiles the detector looks at; the observation a learned
one sees; the registry that builds one by name."""
