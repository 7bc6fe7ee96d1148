"""scope: look where it matters in high-resolution aerial video.

The pipeline's stages, one subpackage each: frames (`sources`) -> observation and policy
(`policies`) -> crops of the tile grid (`core.grid`) -> detector (`detectors`) -> tracker
(`tracking`) -> writers (`writers`), all passing `core.detections.Detections`. `pipeline` is
the frame loop, `batch` runs it over inputs, `cli` is the command line; docs/architecture.md
says what may import what.
"""

import os

# FFmpeg's own decoder chatter would bury scope's one-line errors; keep it quiet unless asked.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")

__version__ = "0.1.0"


def __getattr__(name: str):
    """`scopecli.track` without importing the pipeline (onnxruntime, OpenCV) for `import scopecli`."""
    if name == "track":
        from scopecli.api import track

        return track
    raise AttributeError(f"module 'scopecli' has no attribute {name!r}")
