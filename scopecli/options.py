"""What a `scope detect` run is built from, by stage: frozen and typed, one field per option.

The command line (with its YAML config, which fills the same options), `scopecli.track` and
a Ray worker build a run's stages from these objects (`api`), so a misspelt option fails where
the object is made, not in the branch that reads it, and every option is read in one place.
`scope eval` shares the detector, view and tracker options. Field names are the long option
names (`--max-look-gap` is `max_look_gap`); defaults are the command line's.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from scopecli.core.defaults import OBS_SIZE
from scopecli.core.errors import ScopeError
from scopecli.core.grid import AUTO
from scopecli.policies.scout import shipped_scout
from scopecli.sources.palettes import NONE
from scopecli.tracking.tracker import Tracker
from scopecli.writers import WRITERS

# The shipped scout where this installation has it (it ships with the package): at its default
# budget it spends round-robin:4's calls a frame, where it chooses, at under a millisecond a
# frame (README, "The shipped policy"); else the fixed schedule it beats at the same compute.
DEFAULT_POLICY = "scout" if shipped_scout() else "round-robin:4"
NMS_IOU = 0.45  # class-aware NMS of the detector's boxes
SUMMARY = "summary"  # the output that is no writer's: <name>.summary.json, written last
OUTPUTS = (*WRITERS, SUMMARY)  # every output, by name (each a --NAME/--no-NAME flag)


def split_list(value: str | None) -> list[str] | None:
    """`car, truck,bus` as a list; nothing given (or only commas) is None."""
    items = [v.strip() for v in (value or "").split(",") if v.strip()]
    return items or None


def parse_class_map(value: str | None) -> dict[str, str]:
    """`truck=vehicle,bus=vehicle` as a dict; an entry that is not SOURCE=TARGET is one line."""
    pairs = {}
    for item in split_list(value) or []:
        src, sep, dst = item.partition("=")
        if not sep or not src or not dst:
            raise ScopeError(f"--class-map entry {item!r} is not SOURCE=TARGET, e.g. truck=vehicle")
        pairs[src.strip()] = dst.strip()
    return pairs


@dataclass(frozen=True)
class DetectorOptions:
    """The detector, and where it and the policy run."""

    detector: Path | None = None  # the ONNX model; None: the shipped aerial-vehicle detector
    detector_format: str = "auto"  # its output layout; auto reads it off the model
    labels: Path | None = None  # class names, one per line (else the model's)
    conf: float | None = None  # score threshold; None: the model's own (scope.conf), else 0.25
    nms_iou: float = NMS_IOU
    classes: str | None = None  # keep only these, comma-separated: "car,truck"
    class_map: str | None = None  # rename, merging: "truck=vehicle,car=vehicle"
    device: str | None = None  # cpu, cuda, cuda:1 ...; None: CUDA where onnxruntime has it
    providers: str | None = None  # onnxruntime providers by name, comma-separated (instead of device)
    threads: int = 0  # onnxruntime intra-op threads; 0: the detector one per core, the policy its own rule


@dataclass(frozen=True)
class ViewOptions:
    """Where to look: the policy, its model and floor, the zoom grid and the observation."""

    policy: str = DEFAULT_POLICY
    policy_model: Path | None = None  # scopenet's ONNX model; None: the shipped one
    max_look_gap: int | None = None  # the learned policy's floor; None: its default; 0: none
    budget: float | None = None  # detector calls a frame; None: scout's default, none for the others
    grid: tuple[int, int] = AUTO  # rows x cols; AUTO: tiles of about the detector's input
    overlap: float = 0.0
    obs_size: tuple[int, int] = OBS_SIZE  # the policy's observation, width x height


@dataclass(frozen=True)
class TrackerOptions:
    """The tracker that carries every object between looks."""

    tracker: str = "flow"
    match_iou: float = Tracker.MATCH_IOU
    max_misses: int = Tracker.MAX_MISSES
    max_lost: int = Tracker.MAX_LOST
    score_half_life: float = Tracker.SCORE_HALF_LIFE  # frames; 0: a carried box keeps its detection's score


@dataclass(frozen=True)
class SourceOptions:
    """Which frames of each input are read."""

    fps: float | None = None  # frame rate of image folders and caller's frames (None: 30)
    camera: tuple[int, ...] = ()  # also read these cameras, as inputs camera:N
    reconnect: int = 3  # reconnections in a row of a lost stream before its outputs are kept as partial
    palette: str = NONE  # the thermal palette the inputs were recorded in, read back as white-hot grey
    start: float = 0.0  # seconds in
    end: float | None = None  # stop at this many seconds in
    max_frames: int | None = None


@dataclass(frozen=True)
class OutputOptions:
    """What is written for each input, and how the video is encoded."""

    outputs: tuple[str, ...] = tuple(k for k in OUTPUTS if k == SUMMARY or WRITERS[k].default)
    video_width: int = 1920  # the annotated video's largest width; 0: the frames' own
    codec: str = "h264"
    crf: int | None = None
    preset: str | None = None
    skip_existing: bool = False  # skip inputs whose outputs are complete for the same input and settings

    @property
    def video(self) -> bool:
        return "video" in self.outputs


_STAGES = {"detection": DetectorOptions, "view": ViewOptions, "tracking": TrackerOptions, "source": SourceOptions,
           "output": OutputOptions}


@dataclass(frozen=True)
class DetectOptions:
    """Everything a `scope detect` run is built from, stage by stage."""

    detection: DetectorOptions = field(default_factory=DetectorOptions)
    view: ViewOptions = field(default_factory=ViewOptions)
    tracking: TrackerOptions = field(default_factory=TrackerOptions)
    source: SourceOptions = field(default_factory=SourceOptions)
    output: OutputOptions = field(default_factory=OutputOptions)

    @classmethod
    def from_flat(cls, values: Mapping[str, object]) -> DetectOptions:
        """From one value per option name, as the command line gives them: each output as its
        flag's boolean, every other option to the stage that has it. A name no stage has is an
        error here, before anything is built."""
        left = dict(values)
        flags = {k: left.pop(k) for k in OUTPUTS if k in left}
        if flags:
            left["outputs"] = tuple(k for k in OUTPUTS if flags.get(k, k in OutputOptions().outputs))
        parts = {}
        for stage, kind in _STAGES.items():
            names = {f.name for f in fields(kind)}
            parts[stage] = kind(**{k: left.pop(k) for k in list(left) if k in names})
        if left:
            raise TypeError(f"not options of scope detect: {', '.join(sorted(left))}")
        return cls(**parts)

    def flat(self) -> dict[str, object]:
        """One value per option name (outputs as one tuple): the summary's settings come from it."""
        return {k: v for stage in _STAGES for k, v in asdict(getattr(self, stage)).items()}
