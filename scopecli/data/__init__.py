"""Annotated sequences: dataset readers, `scope synth`'s scenes, and the ideal world the policy
is trained and scored in."""
