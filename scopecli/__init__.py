"""scope: look where it matters in high-resolution aerial video.

Pipeline stages, one module each:
frame source (`source`) -> observation (`observation`) -> policy (`policies`) ->
crop (`tiles`) -> detector (`detector`, `decoders`) -> tracker (`tracker`, `motion`) ->
writers (`writers`). `pipeline` wires them together; `cli` is the command line.
"""

import os

# FFmpeg's own decoder chatter would bury scope's one-line errors; keep it quiet unless asked.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")

__version__ = "0.1.0"
