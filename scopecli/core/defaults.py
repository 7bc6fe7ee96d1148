"""The defaults several stages must agree on, in one place.

The shipped policy was trained on 640x360 views of 1080p footage and picks among the tiles of
a 2x3 grid; the shipped detector takes 640x640 tiles. A policy model states its own sizes in
its metadata; these are what is assumed where nothing says otherwise.
"""

OBS_SIZE = (640, 360)  # the policy's observation, width x height
OBS_SIZE_TEXT = f"{OBS_SIZE[0]}x{OBS_SIZE[1]}"
GRID = (2, 3)  # the policy's zoom grid, rows x cols
GRID_TEXT = f"{GRID[0]}x{GRID[1]}"
DETECTOR_INPUT = (640, 640)  # width x height: the shipped detector's, and tiles for the ideal one
