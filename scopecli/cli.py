"""The `scope` command line."""

from __future__ import annotations

import contextlib
import importlib
import json
import logging
import sys
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import click
from tqdm import tqdm

from scopecli import __version__, api, batch, cluster, configfile, pipeline
from scopecli.core.defaults import DETECTOR_INPUT, OBS_SIZE_TEXT
from scopecli.core.errors import ScopeError
from scopecli.core.grid import parse_grid, parse_size
from scopecli.core.redact import redact, redact_all
from scopecli.detectors.decoders import FAMILIES
from scopecli.detectors.session import DEVICES
from scopecli.options import DEFAULT_POLICY, NMS_IOU, DetectOptions, ViewOptions, split_list
from scopecli.policies.base import Policy
from scopecli.policies.floor import parse_budgets
from scopecli.policies.registry import POLICY_NAMES, Spec, make_policy
from scopecli.policies.scopenet import shipped_policy
from scopecli.policies.scout import shipped_scout
from scopecli.sources.frames import expand_inputs
from scopecli.sources.palettes import NAMES as PALETTE_NAMES
from scopecli.sources.palettes import NONE
from scopecli.tracking.motion import TRACKERS, check_opencv
from scopecli.tracking.tracker import Tracker
from scopecli.training import hyperparameters
from scopecli.writers import WRITERS
from scopecli.writers.encoder import CODECS, Encoding

log = logging.getLogger("scope")

EXIT_OK, EXIT_INPUT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


class _BarSafeHandler(logging.Handler):
    """Log lines through tqdm, which clears a progress bar's line first and redraws the bar
    after: a message never ends up glued to the end of a bar."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            tqdm.write(self.format(record), file=sys.stderr)
        except Exception:
            self.handleError(record)


class _Redacted(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        return redact(super().format(record))


def _setup_logging(quiet: bool) -> None:
    handler = _BarSafeHandler()
    handler.setFormatter(_Redacted("scope: %(message)s"))
    log.handlers[:] = [handler]
    log.setLevel(logging.WARNING if quiet else logging.INFO)
    log.propagate = False


class ScopeGroup(click.Group):
    """Click, with every error as one line (`scope: ...`): usage errors and scope's own
    (`ScopeError`, exit 2 unless raised inside `exiting_with`), instead of Click's three-line
    usage block or a traceback."""

    def main(self, args: list[str] | None = None, prog_name: str | None = None, complete_var: str | None = None,
             standalone_mode: bool = True, **extra: object) -> int:
        try:
            code = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except ScopeError as exc:
            click.echo(f"scope: {redact(str(exc))}", err=True)
            code = getattr(exc, "exit_code", EXIT_USAGE)
        except click.UsageError as exc:
            where = f" (see '{exc.ctx.command_path} --help')" if exc.ctx is not None else ""
            click.echo(f"scope: {exc.format_message()}{where}", err=True)
            code = EXIT_USAGE
        except click.ClickException as exc:
            click.echo(f"scope: {exc.format_message()}", err=True)
            code = exc.exit_code
        except click.Abort:
            click.echo("scope: interrupted", err=True)
            code = EXIT_INTERRUPTED
        code = code if isinstance(code, int) else EXIT_OK
        if standalone_mode:
            sys.exit(code)
        return code


@contextlib.contextmanager
def exiting_with(code: int) -> Iterator[None]:
    """Scope errors raised inside exit with `code` (the default is EXIT_USAGE)."""
    try:
        yield
    except ScopeError as exc:
        exc.exit_code = code
        raise


class _Size(click.ParamType):
    """WIDTHxHEIGHT (or ROWSxCOLS for a grid), each at least `least`."""

    def __init__(self, what: str, parse: Callable[[str], tuple[int, int]], least: int) -> None:
        self.name, self.parse, self.least = what, parse, least

    def convert(self, value: object, param: click.Parameter | None, ctx: click.Context | None) -> tuple[int, int]:
        if isinstance(value, tuple):
            return value
        try:
            pair = self.parse(str(value))
        except ValueError as exc:
            self.fail(str(exc), param, ctx)
        if min(pair) < self.least:
            self.fail(f"{value!r}: each side must be at least {self.least}", param, ctx)
        return pair


SIZE = _Size("size", parse_size, 16)  # an observation or frame smaller than 16 px shows nothing
GRID = _Size("grid", parse_grid, 0)  # parse_grid refuses empty grids; (0, 0) is auto


def _load_config(ctx: click.Context, param: click.Parameter, value: str | None) -> str | None:
    if value:
        ctx.default_map = {**(ctx.default_map or {}), **configfile.load(Path(value), ctx.command)}
    return value


def _thresholds(value: str) -> list[float]:
    try:
        return [float(c) for c in split_list(value) or []]
    except ValueError:
        raise ScopeError(f"--containment {value!r} is not a comma-separated list of numbers") from None



def _prepare_output(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise ScopeError(f"{out}: output path exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".scope-write-test"):
            pass
    except OSError as exc:
        raise ScopeError(f"{out}: output folder is not writable ({exc.strerror or exc})") from None


EXAMPLES = """
\b
Examples:
  scope detect flight.mp4 -o out/
  scope detect flight.mp4 -o out/ --budget 0.1                         # a detector call every 10 frames
  scope detect flight.mp4 -o out/ --detector yolox_nano.onnx --classes car,truck,bus
  scope detect sequences/uav0000086_00000_v/ -o out/ --policy tiles --detector model.onnx
  find footage -name '*.mp4' | scope detect - -o out/ --skip-existing --config detect.yaml
  scope detect rtsp://192.168.1.10:8554/live -o out/ --reconnect 10    # a drone's feed, until Ctrl-C
  scope detect --camera 0 -o out/ --max-frames 900
  scope detect night-ironbow.mp4 -o out/ --palette ironbow             # thermal video in a false-colour palette
  find archive -name '*.mp4' | scope detect - -o out/ --workers 8 --segment-seconds 60   # on a local Ray
"""


@click.group(cls=ScopeGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="scope")
def main() -> None:
    """scope: a learned policy picks where the detector looks in high-resolution aerial video."""


def _with(options: list) -> object:
    def decorate(f: object) -> object:
        for option in reversed(options):
            f = option(f)
        return f

    return decorate


CONFIG = click.option("--config", type=click.Path(dir_okay=False), callback=_load_config, is_eager=True,
                      expose_value=False, help="YAML file of options (keys as the long option names); flags override it.")
DETECTOR_OPTIONS = [
    click.option("--detector-format", type=click.Choice(["auto", *FAMILIES]), default="auto", show_default=True,
                 help="Output layout of the detector; auto reads it off the model."),
    click.option("--labels", type=click.Path(exists=True, dir_okay=False, path_type=Path),
                 help="Class names, one per line (else from the model)."),
    click.option("--conf", type=click.FloatRange(0, 1),
                 help="Confidence threshold [default: the model's own (scope.conf metadata), else 0.25]."),
    click.option("--nms-iou", type=click.FloatRange(0, 1), default=NMS_IOU, show_default=True,
                 help="IoU of class-aware NMS."),
    click.option("--classes", help="Keep only these classes, by name: car,truck,bus."),
    click.option("--class-map", help="Rename classes, merging them: truck=vehicle,car=vehicle."),
    click.option("--device", help=f"Where the detector and the policy run: {', '.join(DEVICES)}, with a device number "
                                  "where it has one (cuda:1) [default: CUDA where onnxruntime has it, else the CPU]."),
    click.option("--providers", help="onnxruntime execution providers by name, in order (instead of --device)."),
    click.option("--threads", type=click.IntRange(0), default=0,
                 help="onnxruntime intra-op threads of the detector and the policy (0: the detector one per core, "
                      "the policy one beside the video's encoding, else two)."),
]
VIEW_OPTIONS = [
    click.option("--policy-model", type=click.Path(exists=True, dir_okay=False, path_type=Path),
                 help="The learned policy's model: a ScopeNet ONNX file for --policy scopenet, a scout JSON file "
                      "(scope train --target scout) for --policy scout [default: the shipped one, if any]."),
    click.option("--budget", type=click.FloatRange(0, 1, min_open=True),
                 help="Detector calls a frame, on average: scout, scopenet and round-robin (without :N) spend this "
                      "many, the policy choosing where and when, no tile waiting more than twice round-robin's "
                      "turn; where that turn is 30 frames or less (0.25 on 1080p's 2x3), round-robin runs in a "
                      "learned policy's place [default: scout 0.25; scopenet and round-robin none]."),
    click.option("--max-look-gap", type=click.IntRange(0),
                 help="The learned policy's floor: look at any tile unvisited for this many frames, and use "
                      "round-robin:4 on frames the policy was not made for (0: no floor, the policy alone); given, "
                      "the policy runs under a budget whatever round-robin's turn [default: under a budget B, "
                      "2 x tiles / B; without one 4 frames per tile, 24 on 2x3, so that a policy that stops zooming "
                      "becomes round-robin:4]."),
    click.option("--grid", type=GRID, default="auto", show_default=True,
                 help="Zoom grid, ROWSxCOLS; auto: tiles of about the detector's input at full resolution (2x3 on 1080p). "
                      "scopenet uses the grid it was trained for."),
    click.option("--overlap", type=click.FloatRange(0, 0.9), default=0.0, show_default=True, help="Tile overlap fraction."),
    click.option("--obs-size", type=SIZE, default=OBS_SIZE_TEXT, show_default=True,
                 help="Policy observation size, WIDTHxHEIGHT."),
]
PALETTE = click.option(
    "--palette", type=click.Choice(list(PALETTE_NAMES)), default=NONE, show_default=True,
    help="Thermal footage: the palette the camera recorded in, read back as the white-hot grey the detector knows "
         "(black-hot; ironbow: brightness rises with heat, also inferno, hot iron; rainbow: blue cold to red hot, "
         "also jet). The annotated video shows the frames so read. none: the frames as they are; auto: each input "
         "as its first frame looks (ironbow, rainbow or none), for a batch of mixed footage.")
ENCODING_OPTIONS = [
    click.option("--codec", type=click.Choice(list(CODECS)), default="h264", show_default=True,
                 help="Video codec: h264 plays everywhere, av1 is smallest and slowest, mpeg4 for old players."),
    click.option("--crf", type=int, help="Video quality, lower is better: h264 0-51 [23], av1 1-63 [35], "
                                         "mpeg4 2-31 (a fixed quantiser) [4]."),
    click.option("--preset", help="Encoder speed against file size: h264 ultrafast [default] to veryslow, "
                                  "av1 13 (fastest) to 0 [10]."),
]
# one --NAME/--no-NAME flag per registered writer
OUTPUT_OPTIONS = [click.option(f"--{w.flag or name}/--no-{w.flag or name}", name, default=w.default, help=w.help)
                  for name, w in WRITERS.items()]
TRACKER_OPTIONS = [
    click.option("--tracker", type=click.Choice(TRACKERS), default="flow", show_default=True,
                 help="flow: fast multi-object optical flow; csrt, kcf: OpenCV per-object trackers."),
    click.option("--match-iou", type=click.FloatRange(0, 1), default=Tracker.MATCH_IOU, show_default=True,
                 help="Least IoU for a detection to continue a track."),
    click.option("--max-misses", type=click.IntRange(1), default=Tracker.MAX_MISSES, show_default=True,
                 help="Looks in a row that miss a track before it ends."),
    click.option("--max-lost", type=click.IntRange(0), default=Tracker.MAX_LOST, show_default=True,
                 help="Frames in a row the tracker may lose an object before its track ends."),
    click.option("--score-half-life", type=click.FloatRange(0), default=Tracker.SCORE_HALF_LIFE, show_default=True,
                 help="Frames over which a carried box's score halves since a detection last set it, so that the "
                      "box files rank boxes as sure as they are (0: it keeps the detection's score)."),
]


def _given(ctx: click.Context) -> frozenset[str]:
    """The view options the user set on the command line or in a config, not left at default."""
    return frozenset(k for k in ("grid", "obs_size") if ctx.get_parameter_source(k).name != "DEFAULT")


def _unused_policy_model(v: ViewOptions, learned: bool) -> None:
    if v.policy_model is not None and not learned:
        log.warning(f"--policy-model {v.policy_model}: not used by this policy (only by scopenet and scout)")


@main.command(epilog=EXAMPLES)
@click.argument("inputs", nargs=-1)
@click.option("-o", "--output", type=click.Path(path_type=Path), required=True, help="Folder for the outputs.")
@CONFIG
@click.option("--detector", type=click.Path(path_type=Path),
              help="ONNX detector model (YOLO family) [default: the shipped aerial-vehicle detector].")
@_with(DETECTOR_OPTIONS)
@click.option("--policy", default=DEFAULT_POLICY, show_default=True,
              help=f"Where to look: {', '.join(POLICY_NAMES)} "
                   "(default: scopenet where a trained policy ships, else round-robin:4).")
@_with(VIEW_OPTIONS)
@_with(TRACKER_OPTIONS)
@click.option("--fps", type=click.FloatRange(min=0, min_open=True), help="Frame rate of image folders (default 30).")
@PALETTE
@click.option("--camera", type=click.IntRange(0), multiple=True, help="Also read this camera (repeatable; as the input "
              "camera:N). Live: Ctrl-C ends it, keeping its outputs.")
@click.option("--reconnect", type=click.IntRange(0), default=3, show_default=True,
              help="Times in a row to reconnect a stream URL whose connection is lost, before its outputs are kept as "
                   "partial (a connection that gives frames again starts the count afresh).")
@click.option("--start", type=click.FloatRange(min=0), default=0.0, help="Begin this many seconds in (frame numbers in "
              "the box files stay the input's).")
@click.option("--end", type=click.FloatRange(min=0, min_open=True), help="Stop at this many seconds in.")
@click.option("--max-frames", type=click.IntRange(1), help="Process at most this many frames.")
@_with(OUTPUT_OPTIONS)
@click.option("--video-width", type=click.IntRange(0), default=1920, show_default=True,
              help="Largest width of the annotated video: wider frames are scaled down for it (4K encodes 4x "
                   "slower than 1080p); the box files keep full resolution. 0: the frames' own size.")
@_with(ENCODING_OPTIONS)
@click.option("--summary/--no-summary", default=True, help="Write <name>.summary.json.")
@click.option("--skip-existing", is_flag=True,
              help="Skip inputs whose outputs are complete for the same input, models and options (see the summary).")
@click.option("--workers", type=click.IntRange(1), help="Run the inputs in parallel on a local Ray of this many CPUs "
              "(pip install 'scope-aerial[ray]').")
@click.option("--ray", "ray_address", metavar="ADDRESS", help="Run the inputs on an existing Ray cluster "
              "(auto: the RAY_ADDRESS environment variable).")
@click.option("--task-cpus", type=click.FloatRange(0, min_open=True), default=1.0, show_default=True,
              help="CPUs each input's task asks Ray for; the detector's threads follow it.")
@click.option("--task-gpus", type=click.FloatRange(0), default=0.0, show_default=True,
              help="GPUs (a fraction) each task asks Ray for, with --device cuda.")
@click.option("--segment-seconds", type=click.FloatRange(1), help="With --workers or --ray: split videos longer than "
              "this into segments, one task each, their track ids stitched (segments overlap by 2 s).")
@click.option("--return-outputs", is_flag=True, help="Workers send the files back and this process writes them "
              "(a cluster without storage the workers share).")
@click.option("-q", "--quiet", is_flag=True, help="No progress bar or log lines; errors still go to stderr.")
@click.pass_context
def detect(ctx: click.Context, inputs: tuple[str, ...], output: Path, quiet: bool, **o: object) -> None:
    """Track objects in aerial videos or image-sequence folders.

    INPUTS are video files, image folders, images (a still is one frame; 16-bit and float
    thermal frames are stretched to 8 bits), globs, stream URLs (rtsp, rtmp, http(s), udp, srt),
    camera:N, or - to read them from stdin (one a line; # starts a comment line). Per input,
    OUTPUT gets MOT, VisDrone and COCO box files, an annotated video and a summary; stdout
    gets one JSON line per input. Exit code 0: all inputs done; 1: some failed; 2: bad usage;
    130: interrupted (Ctrl-C or SIGTERM; unfinished files are removed).
    """
    _setup_logging(quiet)
    where, options = split_options(o)
    if where.workers or where.address:
        cluster.need_ray()
        if where.address:
            where = replace(where, address=cluster.reachable(where.address))
    elif where.return_outputs or where.segment_seconds:
        raise ScopeError(f"{'--return-outputs' if where.return_outputs else '--segment-seconds'} goes with --workers or --ray")
    frames = "frames" in options.output.outputs
    if where.segment_seconds and (frames or where.return_outputs):
        raise ScopeError(f"--segment-seconds does not go with {'--save-frames' if frames else '--return-outputs'}")
    with batch.Interrupt().installed() as interrupt:
        try:
            job, runner, items = _detect_batch(ctx, list(inputs), output, quiet, options, interrupt)
        except KeyboardInterrupt:
            click.echo("scope: interrupted", err=True)
            ctx.exit(EXIT_INTERRUPTED)
        failed = 0
        records = cluster.run(job, runner, items, where, interrupt) if where.workers or where.address else runner.run(items)
        try:
            for record in records:
                click.echo(json.dumps(redact_all(record)))
                failed += record["status"] in ("failed", "partial")
        except KeyboardInterrupt:
            click.echo("scope: interrupted; unfinished outputs removed", err=True)
            ctx.exit(EXIT_INTERRUPTED)
        if interrupt.requested:  # a live input that a signal ended was the last one: its outputs stand
            click.echo("scope: interrupted; the live input's outputs were kept", err=True)
            ctx.exit(EXIT_INTERRUPTED)
    ctx.exit(EXIT_INPUT_FAILED if failed else EXIT_OK)


def split_options(o: dict[str, object]) -> tuple[cluster.Cluster, DetectOptions]:
    """`detect`'s keyword arguments (all but the inputs, -o and -q): where the inputs run, and
    what each run is built from."""
    rest = dict(o)
    where = cluster.Cluster(rest.pop("workers"), rest.pop("ray_address"), rest.pop("task_cpus"), rest.pop("task_gpus"),
                            rest.pop("return_outputs"), rest.pop("segment_seconds"))
    return where, DetectOptions.from_flat(rest)


# Options that do not change what `detect` writes, left out of the settings a summary records
# (the models are recorded by path and sha256).
_NOT_SETTINGS = {"detector", "policy_model", "labels", "device", "providers", "threads", "skip_existing", "camera",
                 "reconnect", "outputs"}


@dataclass(frozen=True)
class DetectJob:
    """What a `scope detect` run is built from: its options, which of them the user set (not
    their defaults), the output folder. Plain data, so a Ray worker builds the same stages and
    batch runner from it as this process does."""

    options: DetectOptions
    given: frozenset[str]
    output: Path
    quiet: bool = False
    cwd: str | None = None  # where relative paths start; a Ray worker moves there
    cpus: float | None = None  # a Ray task's CPUs, which it does not see as its own (None: the process's cores)

    def stages(self) -> tuple[batch.Stages, dict[str, object]]:
        """The stages every input runs through, and the settings its summary records; models
        and options are checked here, each failure one line."""
        d, v, src, out = self.options.detection, self.options.view, self.options.source, self.options.output
        detector = api.detector_of(d)
        policy_options = api.policy_options(d, v, detector.tile, out.video)
        policy = make_policy(v.policy, **policy_options)
        grid, obs_size = api.view(policy, v.grid, v.overlap, detector.tile, v.obs_size, self.given)
        _unused_policy_model(v, getattr(policy, "path", None) is not None)
        models = {"detector": detector.path, "policy_model": getattr(policy, "path", None),
                  "labels": Path(d.labels) if d.labels else None}
        settings = {k: ({"path": str(p), "sha256": batch.sha256(p)} if p is not None else None) for k, p in models.items()}
        settings.update({k: value for k, value in sorted(self.options.flat().items()) if k not in _NOT_SETTINGS},
                        grid=grid.label, overlap=grid.overlap, obs_size=f"{obs_size[0]}x{obs_size[1]}",
                        conf=detector.conf, budget=getattr(policy, "budget", None))  # scout's default too
        built = [policy]  # the first input runs the policy built here; the others get fresh ones

        def fresh_policy() -> Policy:
            return built.pop() if built else make_policy(v.policy, **policy_options)

        encoding = Encoding(out.codec, out.crf, out.preset)
        flow = None if self.cpus is None else self.cpus >= pipeline.FLOW_THREAD_CORES
        return batch.Stages(detector, detector.names, fresh_policy, lambda: api.tracker_of(self.options.tracking), grid,
                            obs_size, src.fps, out.video_width, (src.start, src.end, src.max_frames), encoding,
                            src.reconnect, src.palette, flow), settings

    def runner(self, stages: batch.Stages, settings: dict[str, object], interrupt: batch.Interrupt | None = None,
               sweep: bool = True) -> batch.Batch:
        out = self.options.output
        outputs = [k for k in batch.OUTPUT_SUFFIXES if k in out.outputs]
        return batch.Batch(self.output, stages, outputs, settings, out.skip_existing, self.quiet, interrupt, sweep)


def _detect_batch(ctx: click.Context, inputs: list[str], output: Path, quiet: bool, options: DetectOptions,
                  interrupt: batch.Interrupt) -> tuple[DetectJob, batch.Batch, list[batch.Item]]:
    """Everything checked before the first frame: inputs, output folder, models, options,
    output names."""
    src = options.source
    paths = expand_inputs(inputs) + [f"camera:{index}" for index in src.camera]
    if not paths:
        raise ScopeError("no inputs given (pass files, folders, globs, stream URLs, camera:N, or - for stdin)")
    if src.end is not None and src.end <= src.start:
        raise ScopeError(f"--end {src.end:g} must come after --start {src.start:g}")
    job = DetectJob(options, _given(ctx), output, quiet)
    stages, settings = job.stages()
    if (warning := check_opencv(options.tracking.tracker)) is not None:
        log.warning(warning)
    _prepare_output(output)
    interrupt.check()
    runner = job.runner(stages, settings, interrupt)
    return job, runner, runner.plan(paths)


SYNTH_EXAMPLES = """
\b
Examples:
  scope synth data/ --seed 3 --frames 300                         # procedural roads, 1080p
  scope synth data/ --size 3840x2160 --objects 200 --name city4k
  scope synth data/ --background still.jpg --labels still.txt     # fly over a labelled photo
  scope synth clip/ --background site.jpg --frames 240 --fps 24   # unlabelled: a clip to watch
"""


@main.command(epilog=SYNTH_EXAMPLES)
@click.argument("output", type=click.Path(file_okay=False, path_type=Path))
@click.option("--name", help="Sequence name (default: procedural-<seed> or flyover-<photo>-<seed>).")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--frames", type=click.IntRange(1), default=300, show_default=True)
@click.option("--size", type=SIZE, default="1920x1080", show_default=True, help="Frame size, WIDTHxHEIGHT.")
@click.option("--fps", type=click.FloatRange(min=1), default=30.0, show_default=True)
@click.option("--objects", type=click.IntRange(0), default=80, show_default=True, help="Vehicles (procedural).")
@click.option("--speed", type=click.FloatRange(0), default=3.0, show_default=True, help="Top vehicle speed, px/frame.")
@click.option("--altitude-change", type=click.FloatRange(0, 0.5), default=0.15, show_default=True,
              help="Zoom swing as the camera climbs and descends.")
@click.option("--roll", type=click.FloatRange(0, 20), default=2.0, show_default=True, help="Camera roll, degrees.")
@click.option("--pan", type=(float, float), default=(2.0, 1.0), show_default=True, metavar="DX DY",
              help="Camera pan, px/frame (procedural; 0 0 hovers).")
@click.option("--every", type=click.IntRange(1), default=1, show_default=True,
              help="Keep one frame in N, from the first: a time-lapse, everything moving N times as far a frame.")
@click.option("--background", type=click.Path(exists=True, dir_okay=False, path_type=Path), help="Aerial photo to fly over.")
@click.option("--labels", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="YOLO labels of the photo (without: a clip with no true boxes, to watch, not to score).")
@click.option("--names", type=click.Path(exists=True, dir_okay=False, path_type=Path), help="Class names of the labels.")
@click.option("--video/--no-video", default=True, help="Also write <name>.mp4.")
@_with(ENCODING_OPTIONS)
@click.option("--bitrate", type=click.IntRange(100), help="Average bit rate of the mp4 in kbit/s, in place of --crf.")
def synth(output: Path, name: str | None, seed: int, frames: int, size: tuple[int, int], fps: float, objects: int, speed: float,
          altitude_change: float, roll: float, pan: tuple[float, float], every: int, background: Path | None,
          labels: Path | None, names: Path | None, video: bool, codec: str, crf: int | None, preset: str | None,
          bitrate: int | None) -> None:
    """Render a synthetic aerial sequence with exact boxes, in VisDrone-VID layout.

    OUTPUT gets sequences/<name>/0000001.jpg..., annotations/<name>.txt and <name>.mp4;
    every command that reads data (eval, train) reads it.
    """
    from scopecli.data import synth as synthetic

    _setup_logging(False)
    encoding = Encoding(codec, crf, preset, bitrate * 1000 if bitrate else None)
    width, height = size
    span = synthetic.TimeLapse.span(frames, every)  # the scene's own frames
    if background is not None:
        scene = synthetic.fly_over_photo(background, labels, names, width, height, seed, span, altitude_change, roll)
        name = name or f"flyover-{background.stem}-{seed}"
        if labels is None:
            log.warning("%s: no --labels, so annotations/%s.txt is empty: score nothing on it", background, name)
    elif labels is not None:
        raise ScopeError("--labels needs --background (the photo they label)")
    else:
        scene = synthetic.roads(width, height, objects, seed, span, speed, altitude_change, roll, pan)
        name = name or f"procedural-{seed}"
    if every > 1:
        scene = synthetic.TimeLapse(scene, every)
    _prepare_output(output)
    seq = synthetic.write_visdrone(output, name, scene, frames, fps, video, encoding=encoding)
    click.echo(json.dumps({"sequence": str(seq), "annotations": str(output / "annotations" / f"{name}.txt"),
                           "frames": frames, "size": [width, height]}))


EVAL_EXAMPLES = """
\b
Examples:
  scope eval --data data/ --detector yolox_nano.onnx --classes car,truck,bus --categories car,van,truck,bus
  scope eval --data visdrone/ --detector ideal --policy scopenet --policy-model policy.onnx --policy oracle
  scope eval --data data/ --detector model.onnx -o results/ --policy tiles --policy interval:5
  scope eval --data data/ --results out/               # score files scope detect (or another tracker) wrote
  scope eval --data data/ --budgets 0.05,0.1,0.25      # scout against round-robin at each budget
  scope eval --data thermal/ --palette black-hot --policy tiles
"""
IDEAL_TILE = DETECTOR_INPUT  # the ideal detector has no input size: tiles sized as for the shipped one
DEFAULT_EVAL_POLICIES = ("full-frame", "tiles", "interval:5", "round-robin:4", *(["scout"] if shipped_scout() else []),
                         *(["scopenet"] if shipped_policy() else []), "oracle")


@main.command(name="eval", epilog=EVAL_EXAMPLES)
@CONFIG
@click.option("--data", "data", multiple=True, required=True, type=click.Path(path_type=Path),
              help="Annotated sequences (VisDrone, MOTChallenge or YOLO layout); repeatable.")
@click.option("--detector", help="ONNX detector, or 'ideal' for ground truth inside each zoom "
                                 "[default: the shipped aerial-vehicle detector].")
@_with(DETECTOR_OPTIONS)
@click.option("--policy", "policies", multiple=True, help=f"Policies to compare (repeatable; also oracle, random[:R]). "
              f"Default: {', '.join(DEFAULT_EVAL_POLICIES)}.")
@_with(VIEW_OPTIONS)
@_with(TRACKER_OPTIONS)
@PALETTE
@click.option("--results", type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="Score the result files in this folder (<sequence>.mot.txt, .visdrone.txt or .txt: from scope "
                   "detect or another tracker) instead of running policies.")
@click.option("--categories", help="Dataset categories to score, by name: car,van,truck,bus (default: all).")
@click.option("--containment", default=",".join(f"{c:.1f}" for c in (0.5, 0.6, 0.7, 0.8, 0.9, 1.0)), show_default=True,
              help="Containment thresholds of the ideal-recall table.")
@click.option("--ideal-recall/--no-ideal-recall", default=True, help="Also the ideal detector and tracker recall table.")
@click.option("--budgets", help="Compare the policies (default: scout) with round-robin at each of these budgets, "
                                "detector calls a frame (0.05,0.1,0.25), per sequence, in place of the pipeline and "
                                "recall tables.")
@click.option("-o", "--output", type=click.Path(file_okay=False, path_type=Path), help="Folder for CSV, JSON and plots.")
@click.option("-q", "--quiet", is_flag=True, help="No log lines.")
@click.pass_context
def evaluate(ctx: click.Context, data: tuple[Path, ...], detector: str, policies: tuple[str, ...], results: Path | None,
             categories: str | None, containment: str, ideal_recall: bool, budgets: str | None, output: Path | None,
             quiet: bool, **o: object) -> None:
    """Run policies through the same pipeline over annotated sequences and compare them.

    Prints Markdown tables: per policy, AP@0.5, AP@[.5:.95], MOTA, IDF1 and the cost
    (key-frames, detector calls and megapixels per frame, fps, ms per stage); then the recall
    of each policy alone with an ideal detector and tracker, against round-robin and random
    at the same key-frame ratio and the oracle. Tracking always uses the real tracker.

    With --budgets, per budget and sequence: each policy and round-robin held to that many
    detector calls a frame, their AP@0.5, MOTA, HOTA and discovery latency (frames from a
    vehicle's first labelled frame to its first tracked one: median and 90th percentile),
    and with the ideal detector the recall of object-frames beside the oracle's.
    """
    from scopecli.data.datasets import open_dataset
    from scopecli.evaluate import report
    from scopecli.evaluate import runs as ev

    _setup_logging(quiet)
    _need("pycocotools", "motmetrics", "matplotlib", extra="eval")
    seqs = [s.select(split_list(categories)) for d in data for s in open_dataset(d)]
    if results is not None:
        if policies or detector:
            raise ScopeError("--results scores files already written; --policy and --detector run the pipeline: give one")
        _score_results(results, seqs, output)
        return
    budget_list = _budgets(budgets, o.get("budget"))
    specs = list(policies or (["scout"] if budget_list else DEFAULT_EVAL_POLICIES))
    options = DetectOptions.from_flat({**o, "detector": Path(detector) if detector and detector != "ideal" else None})
    d, v = options.detection, options.view
    for seq in seqs:
        seq.frames.palette = options.source.palette
    det = None if detector == "ideal" else api.detector_of(d)
    tile = det.tile if det is not None else IDEAL_TILE
    policy_options = api.policy_options(d, v, tile, video=False)
    # the learned policy whose view (grid, observation size) the learned ones share: ScopeNet's,
    # which has one, before scout, which reads the tracker
    probe = next((s for s in sorted(specs, key=lambda s: Spec.parse(s).name != "scopenet") if Spec.parse(s).learned), None)
    view_policy = make_policy(probe, **policy_options) if probe else None
    for spec in specs:  # fail early on a bad name, or one no budget holds
        if spec != probe or budget_list:
            make_policy(spec, **{**policy_options, "budget": budget_list[0] if budget_list else v.budget}, view=None)
    learned_grid, obs_size = api.view(view_policy, v.grid, v.overlap, tile, v.obs_size, _given(ctx), strict_grid=False)
    _unused_policy_model(v, view_policy is not None)
    fixed_grid = pipeline.GridSpec(*v.grid, v.overlap, tile)

    def grid_of(spec: str) -> pipeline.GridSpec:
        """Each policy on its own grid, as `scope detect` would run it."""
        return learned_grid if Spec.parse(spec).learned else fixed_grid

    if (warning := check_opencv(options.tracking.tracker)) is not None:
        log.warning(warning)
    thresholds = _thresholds(containment)
    if output is not None:
        _prepare_output(output)
    notes = [f"{s.name}: no track ids in the labels; ids assigned by IoU association of consecutive frames"
             for s in seqs if s.ids_assigned]
    if ideal_recall and not budget_list:
        notes += [f"{spec} reads the real tracker: it has no ideal-tracker row; scope eval --budgets measures it with the "
                  "ideal detector and the real tracker" for spec in ev.tracker_readers(specs, policy_options)]
    frames = sum(len(s.truth) for s in seqs)
    log.info(f"{len(seqs)} sequences, {frames} frames, {sum(len(t.xyxy) for s in seqs for t in s.truth)} boxes")
    setting = f"{'ideal detector' if det is None else det.path.name}, {options.tracking.tracker} tracker, {frames} frames " \
              f"in {len(seqs)} sequences"
    if budget_list:
        with exiting_with(EXIT_INPUT_FAILED):
            table = ev.budget_rows(seqs, specs, budget_list, det, lambda: api.tracker_of(options.tracking), grid_of,
                                   obs_size, policy_options)
        click.echo(report.budget_text(table, setting))
        if output is not None:
            report.save_budgets(output, table)
        return
    with exiting_with(EXIT_INPUT_FAILED):
        rows, runs = [], []
        for spec in specs:
            runs.append(run := ev.run_policy(seqs, spec, det, lambda: api.tracker_of(options.tracking), grid_of(spec),
                                             obs_size, policy_options=policy_options))
            rows.append(ev.score(run, seqs, det.names if det is not None else None))
            log.info(f"{run.name}: AP@0.5 {rows[-1]['AP50']:.3f}, {run.stats.summary()['fps']} fps")
        recall = ev.recall_rows(seqs, specs, grid_of, obs_size, thresholds, policy_options) if ideal_recall else []
    sequences = ev.sequence_rows(runs, seqs) if len(seqs) > 1 else None
    click.echo(report.text(rows, recall, thresholds, notes, setting, sequences=sequences))
    if output is not None:
        report.save(output, rows, recall, thresholds, notes, sequences)

def _train_options(f: object) -> object:
    """One option per hyperparameter of either target. Options default to None so that each
    target's own dataclass default applies; the help says which target uses what."""
    for name, per_target in reversed(list(hyperparameters.fields_by_target().items())):
        fld = next(iter(per_target.values()))
        default, text = fld.default, fld.metadata["help"]
        if len(per_target) == 1:
            text += f" [{next(iter(per_target))} only" + ("" if isinstance(default, tuple) else f"; default: {default}") + "]"
        elif not isinstance(default, tuple):
            text += " [default: " + "; ".join(f"{t} {v.default}" for t, v in per_target.items()) + "]"
        flag, meta = name.replace("_", "-"), fld.metadata
        if isinstance(default, bool):
            option = click.option(f"--{flag}/--no-{flag}", default=None, help=text)
        elif isinstance(default, tuple):
            option = click.option(f"--{flag}", multiple=True, help=text)
        else:
            kind = (click.Choice(meta["choices"]) if "choices" in meta
                    else click.Path(exists=True, dir_okay=False) if meta.get("file")
                    else click.IntRange(meta["least"]) if "least" in meta else type(default))
            option = click.option(f"--{flag}", type=kind, default=None, help=text)
        f = option(f)
    return f


def _budgets(value: str | None, budget: object) -> list[float]:
    """`--budgets 0.05,0.1,0.25` as numbers; none given is the empty list."""
    if value is None:
        return []
    if budget is not None:
        raise ScopeError("--budget runs the tables at one budget, --budgets compares several: give one")
    try:
        return parse_budgets(value)
    except ValueError as exc:
        raise ScopeError(f"--budgets {exc}") from None


def _score_results(folder: Path, seqs: list, output: Path | None) -> None:
    """`scope eval --results`: each sequence's result file against its annotations."""
    from scopecli.evaluate import report, results
    from scopecli.evaluate import runs as ev

    if output is not None:
        _prepare_output(output)
    tracks, kinds = [], set()
    with exiting_with(EXIT_INPUT_FAILED):
        for seq in seqs:
            found, names = results.read(results.find(folder, seq), len(seq.truth))
            tracks.append(found)
            kinds.add(tuple(names) if names else None)
        names = list(next(iter(kinds))) if len(kinds) == 1 and None not in kinds else None
        row = ev.accuracy(folder.name, tracks, seqs, names)
    sequences = ev.sequence_rows([ev.PolicyRun(folder.name, tracks, None, None)], seqs) if len(seqs) > 1 else None
    frames = sum(len(s.truth) for s in seqs)
    click.echo(report.text([row], [], [], [], f"{folder}, {frames} frames in {len(seqs)} sequences",
                           "Result files", report.RESULT_COLUMNS, sequences))
    if output is not None:
        report.save(output, [row], [], [], [], sequences)


TRAIN_EXAMPLES = """
\b
Examples:
  scope synth data/ --seed 1 && scope synth data/ --seed 2
  scope train --data data/ --output runs/c320 --updates 20000
  scope train --config train.yaml --resume runs/c320/checkpoints/update-0005000.pt
  scope export-onnx runs/c320/checkpoints/update-0020000.pt -o policy.onnx --fp16
  scope train --target detector --data data/ --data frames/ --output runs/det --epochs 30
  scope train --target detector --arch yolox-nano --pretrained yolox_nano.onnx --classes vehicle --data data/
"""


@main.command(epilog=TRAIN_EXAMPLES)
@CONFIG
@click.option("--target", type=click.Choice(list(hyperparameters.TARGETS)), default="scopenet", show_default=True,
              help="What to train: the ScopeNet policy (A2C), the aerial-vehicle detector, or the scout policy.")
@_train_options
@click.option("-q", "--quiet", is_flag=True, help="No progress bar.")
@click.pass_context
def train(ctx: click.Context, target: str, quiet: bool, **options: object) -> None:
    """Train ScopeNet with A2C, or the vehicle detector, on annotated sequences (needs the
    train extra: torch, gymnasium).

    Prints the final checkpoint as JSON on stdout; metrics.csv and training.png go to --output.
    """
    _setup_logging(quiet)
    _need("torch", "gymnasium", extra="train")
    fields = hyperparameters.fields_by_target()
    given = {k: v for k, v in options.items() if v is not None and v != ()}
    foreign = sorted(k for k in given if target not in fields[k])
    if foreign:
        names = ", ".join("--" + k.replace("_", "-") for k in foreign)
        raise ScopeError(f"{names}: not a hyperparameter of --target {target}")
    if not given.get("data"):
        raise ScopeError("no --data given (annotated sequences to train on)")
    cfg = hyperparameters.TARGETS[target](**{k: tuple(v) if isinstance(v, tuple) else v for k, v in given.items()})
    trainer = importlib.import_module(f"scopecli.training.{hyperparameters.TRAINERS[target]}")
    checkpoint = trainer.train(cfg, quiet)
    click.echo(json.dumps({"checkpoint": str(checkpoint), "metrics": str(Path(cfg.output) / "metrics.csv")}))


EXPORT_EXAMPLES = """
\b
Examples:
  scope export-onnx runs/d/checkpoints/best.pt -o policy.onnx
  scope export-onnx runs/det/checkpoints/best.pt -o vehicles.onnx --weights trunk.pt
  scope export-onnx old-policy.onnx -o policy.onnx
  scope export-onnx weights_export/vehicles.onnx -o vehicles-512.onnx --input-size 512
"""


@main.command(name="export-onnx", epilog=EXPORT_EXAMPLES)
@click.argument("checkpoint", type=click.Path(path_type=Path))
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), required=True, help="ONNX file to write.")
@click.option("--fp16", is_flag=True, help="Store weights in half precision (half the size), if parity holds.")
@click.option("--weights", type=click.Path(dir_okay=False, path_type=Path),
              help="Detector checkpoints: also write its weights alone (no optimiser state) here, the trunk "
                   "`scope train --model D --trunk` starts from.")
@click.option("--input-size", type=int, help="Detectors: export for this input side (px, a multiple of 32). The grid "
                                             "keeps the tiles it was trained for and resizes each into this input: "
                                             "512 in place of 640 costs about 0.65x a call and sees vehicles 0.8x "
                                             "as large.")
@click.pass_context
def export_onnx(ctx: click.Context, checkpoint: Path, output: Path, fp16: bool, weights: Path | None,
                input_size: int | None) -> None:
    """Export a `scope train` checkpoint (policy or detector) to the ONNX model `scope detect` runs.

    Checks that onnxruntime and torch agree; prints the parity as JSON. Given an exported model
    (.onnx, e.g. from an earlier version), writes it again with this version's graph rewrites
    (the same function, faster), after checking that both give the same outputs; with
    --input-size, a detector of this tool's YOLOX-Nano is exported again for that input.
    """
    _need("torch", "onnx", extra="train")
    from scopecli.training.export import export, write_weights

    parity = export(checkpoint, output, fp16, input_size=input_size)
    if weights is not None:
        write_weights(checkpoint, weights)
    click.echo(json.dumps({"model": str(output), "agree": parity.agree, "checked": parity.total,
                           "max_abs_diff": parity.max_abs_diff}))


def _need(*modules: str, extra: str) -> None:
    import importlib.util

    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    if missing:
        raise ScopeError(f"this command needs {', '.join(missing)}: pip install 'scope[{extra}]'")


if __name__ == "__main__":
    main()
