"""The hyperparameters of `scope train`, apart from the trainer so the CLI can list them
without importing torch."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from scopecli.core.defaults import GRID_TEXT, OBS_SIZE_TEXT

MODELS = ("A", "B", "C", "D")  # ScopeNet variants (`policy_net`)
REWARDS = {"model-c": 2.0, "thesis-1": 1.0}  # reward function -> its default zoom cost
# the names of `detector_net.ARCHITECTURES`, here without importing torch (a test ties the two)
DETECTOR_ARCHS = ("vehicle-net", "yolox-nano", "yolox-nano-relu", "yolox-nano-hardswish")

def _h(text: str, default: object, **check: object) -> object:
    """A hyperparameter: its help line, default, and what the CLI checks before any work
    starts (`least`: smallest value; `choices`; `file`: must be an existing file)."""
    return field(default=default, metadata={"help": text, **check})


@dataclass
class TrainConfig:
    """Hyperparameters; each is a `scope train` option and a YAML key."""

    data: tuple[str, ...] = _h("annotated sequences: VisDrone, MOTChallenge or YOLO layout (repeatable)", ())
    output: str = _h("run folder: checkpoints, metrics.csv, training.png", "runs/scopenet")
    val: tuple[str, ...] = _h("annotated sequences scored at every checkpoint, to choose one: the best is also written "
                              "as checkpoints/best.pt. Keep them apart from --data and from the sets you report on "
                              "(repeatable)", ())
    obs_size: str = _h("observation WIDTHxHEIGHT (the thesis's and the shipped policy's; 320x180 trains 4x faster)",
                       OBS_SIZE_TEXT)
    grid: str = _h("zoom grid ROWSxCOLS", GRID_TEXT)
    overlap: float = _h("tile overlap fraction", 0.0)
    model: str = _h("A (wide, no auxiliary heads), B (ResNet-18 style), C (the thesis's best), D (the vehicle "
                    "detector's frozen trunk, a mark branch, per-cell scores: the shipped policy's)", "D",
                    choices=MODELS)
    trunk: str = _h("model D: the `scope train --target detector` checkpoint whose trunk, frozen, finds the vehicles "
                    "(default: the shipped policy's, weights_export/vehicle-net.pt)", "", file=True)
    reward: str = _h("model-c (skip +-1, zoom: new objects or -cost) or thesis-1 (zoom 2k-cost, skip 0)", "model-c",
                     choices=tuple(REWARDS))
    zoom_cost: float = _h("cost of a zoom that catches nothing (default 2 for model-c, 1 for thesis-1; < 0: default)", -1.0)
    containment: float = _h("share of a box a zoom must contain to catch it", 0.5)
    zoom_recall: str = _h("how zooms fail in training: 'shipped' (each covered object is found with the shipped "
                          "detector's recall at its size, measured on --data; written to zoom_recall.json), a "
                          "detector ONNX file (the same, with that detector), or 'ideal' (everything covered is found)",
                          "shipped")
    categories: str = _h("dataset categories that count as objects, comma-separated (default: all)", "")
    quadrants: bool = _h("augment: each frame's four quadrants are extra stages", True)
    num_envs: int = _h("parallel environments (sub-processes)", 8, least=1)
    num_steps: int = _h("steps per environment per update (rollout length)", 8, least=1)
    updates: int = _h("number of A2C updates (imitation updates included)", 800, least=1)
    gamma: float = _h("discount", 0.99)
    lr: float = _h("RMSProp learning rate", 7e-4)
    alpha: float = _h("RMSProp smoothing", 0.99)
    eps: float = _h("RMSProp epsilon", 1e-5)
    entropy_coef: float = _h("entropy bonus", 0.01)
    value_coef: float = _h("value loss weight", 0.5)
    aux_coef: float = _h("weight of each count regression loss", 0.5)
    tile_coef: float = _h("weight of the training-only per-tile loss: does this tile hold an untracked object? "
                          "(a dense target that teaches the convolutions to find unmarked vehicles; 0: off)", 1.0)
    max_grad_norm: float = _h("gradient clipping", 0.5)
    normalize_advantages: bool = _h("scale advantages to unit variance per update, so the entropy bonus keeps its weight "
                                    "against returns of +-100 (the thesis's A2C had none)", True)
    imitation_updates: int = _h("warm start: for this many first updates, imitate the greedy oracle (cross-entropy "
                                "on its action; the oracle acts with probability falling from 1 to 0) before A2C "
                                "takes over; 0: pure A2C as in the thesis", 300, least=0)
    perception_steps: int = _h("warm start before any rollout: this many supervised steps (Adam) teaching the "
                               "convolutions and the tile head where unmarked objects are, on random frames with "
                               "random objects marked; 0: none", 600, least=0)
    perception_lr: float = _h("Adam learning rate of the perception warm start", 1e-3)
    perception_batch: int = _h("frames per step of the perception warm start", 16, least=1)
    freeze_perception: bool = _h("after the warm start, train only the recurrent core and heads; the update reuses "
                                 "the rollout's features (no backward pass through the convolutions)", True)
    checkpoint_every: int = _h("updates between checkpoints", 100, least=1)
    seed: int = _h("random seed", 0)
    threads: int = _h("torch threads for the learner (0: torch's default, fastest on a quiet machine; 1 where other "
                      "jobs share the cores)", 0, least=0)
    resume: str = _h("checkpoint to continue from", "", file=True)


@dataclass
class DetectorConfig:
    """Hyperparameters of `scope train --target detector`; each is an option and a YAML key."""

    data: tuple[str, ...] = _h("annotated images or sequences: VisDrone, MOTChallenge or YOLO layout (repeatable; "
                               "each sequence weighs the same in the views drawn, so a folder given twice counts "
                               "twice)", ())
    output: str = _h("run folder: checkpoints, metrics.csv, training.png", "runs/detector")
    arch: str = _h("architecture: vehicle-net (compact, from scratch), yolox-nano (YOLOX-Nano, from --pretrained), "
                   "yolox-nano-relu or yolox-nano-hardswish (the same with ReLU or hard swish in place of SiLU: "
                   "0.76x or 0.84x a call on the CPU)", "vehicle-net",
                   choices=DETECTOR_ARCHS)
    pretrained: str = _h("yolox-nano and its variants: the YOLOX-Nano ONNX file whose weights it starts from: COCO's "
                         "(../shared/models/yolox_nano/yolox_nano.onnx) or one scope exported", "", file=True)
    classes: tuple[str, ...] = _h("class names the detector learns (repeatable): 'vehicle' alone merges every vehicle "
                                  "category; else of car, van, truck, bus", ("car", "van", "truck", "bus"))
    view: int = _h("side of the square training views, px (the model is fully convolutional)", 320, least=32)
    input_size: int = _h("side of the exported model's input, px: the pipeline's tile on 1080p is 640", 640, least=32)
    tile: int = _h("side of the tile `scope detect` cuts, native px, resized into the input (0: the input size). A "
                   "smaller input on the same tile costs less a call and sees vehicles input/tile as large: views are "
                   "zoomed by that, and validation cuts these tiles", 0, least=0)
    width: int = _h("channels of the stride-8 features (the model's size knob)", 48, least=8)
    teacher: str = _h("a YOLOX-Nano scope exported whose scores and boxes the model also learns to match on every "
                      "view (knowledge distillation), such as weights_export/vehicles.onnx: how a yolox-nano-hardswish "
                      "started from its weights wins back what the swap cost", "", file=True)
    distill: float = _h("weight of matching --teacher, beside the loss on the labels", 1.0, least=0)
    blend: str = _h("shares of the fine-tuned weights, comma-separated (e.g. 0.25,0.5,0.75): after the last epoch, its "
                    "weights mixed with the --pretrained start's at each share, each scored on --val; the best of "
                    "them and of the last epoch unmixed is written as checkpoints/blend.pt. A mix keeps some of what "
                    "the start knew and the fine-tune forgot (weight-space ensembling, WiSE-FT)", "")
    batch: int = _h("views per optimiser step", 32, least=1)
    epochs: int = _h("number of epochs", 30, least=1)
    steps_per_epoch: int = _h("optimiser steps per epoch (views are drawn at random, so an epoch is a budget)", 100, least=1)
    lr: float = _h("AdamW peak learning rate (cosine decay after a short warm-up)", 3e-3)
    weight_decay: float = _h("AdamW weight decay", 5e-4)
    val: tuple[str, ...] = _h("annotated sequences scored after every epoch (AP@0.5 on auto-grid tiles), to choose the "
                              "checkpoint: the best epoch is also written as checkpoints/best.pt. Keep them apart from "
                              "--data and from the sets you report on (repeatable)", ())
    scale_min: float = _h("smallest zoom of a view (1080p letterboxed whole into 640 px is 1/3)", 0.25)
    scale_max: float = _h("largest zoom of a view (1 = native resolution, as on a tile; 3 brings 50 px vehicles to "
                          "the 150 px that low flights and 4K show)", 3.0)
    focus: float = _h("share of views centred near a vehicle (the rest anywhere)", 0.7)
    rotate: float = _h("share of views turned by any angle (the rest by quarter turns, whose boxes stay exact)", 0.0)
    oblique: float = _h("share of views tilted by a perspective warp into a 30-60 degree oblique view", 0.0)
    paste: float = _h("share of views (of those seen from straight above) into which 1-8 real vehicles of the same "
                      "sequence, cut out of its frames, are pasted at 8-200 px and any heading, with a shadow", 0.0)
    megapixels_per_sequence: float = _h("image data held per sequence: frames evenly spaced up to this many megapixels "
                                        "(40 frames of 1080p, 250 of 640x512; video frames are redundant)", 83.0)
    seed: int = _h("random seed", 0)
    threads: int = _h("torch threads (0: torch's default)", 0, least=0)
    resume: str = _h("checkpoint to continue from", "", file=True)


@dataclass
class ScoutConfig:
    """Hyperparameters of `scope train --target scout`; each is an option and a YAML key."""

    data: tuple[str, ...] = _h("annotated sequences, fully labelled (repeatable)", ())
    output: str = _h("run folder: each round's network, metrics.csv, scout.json", "runs/scout")
    val: tuple[str, ...] = _h("fully labelled sequences the round and the look threshold are chosen on; keep them "
                              "apart from --data and from the sets you report on (repeatable)", ())
    budgets: str = _h("detector calls a frame the rounds act under and validation scores, comma-separated",
                      "0.05,0.1,0.25")
    rounds: int = _h("rounds of acting and fitting: the first acts at random, each later one with the last network",
                     3, least=1)
    explore: float = _h("share of a later round's looks sent to a random tile", 0.2)
    hidden: int = _h("units of each hidden layer", 32, least=1)
    layers: int = _h("hidden layers", 2, least=0)
    members: int = _h("networks fitted from their own seeds and averaged into one, so that no seed is chosen "
                      "on --val", 5, least=1)
    epochs: int = _h("passes over the records per fit", 20, least=1)
    batch: int = _h("records per Adam step", 256, least=1)
    lr: float = _h("Adam learning rate", 3e-3)
    zoom_recall: str = _h("how zooms fail: 'shipped' (the shipped detector's recall by size, measured on --data), a "
                          "detector ONNX file, or 'ideal'", "shipped")
    zoom_detector: str = _h("'shipped' or a detector ONNX file that answers every zoom itself, on the frames (its "
                            "misses, repeated where a vehicle is hard, and its false finds as they are; each tile of "
                            "each frame computed once): the target is then the untracked vehicles it finds in a tile, "
                            "and --zoom-recall is not used (default: zooms from the labels)", "")
    categories: str = _h("dataset categories that count as objects, comma-separated (default: all)", "")
    seed: int = _h("random seed", 0)
    threads: int = _h("torch threads (0: torch's default)", 0, least=0)

    def budget_list(self) -> list[float]:
        from scopecli.policies.floor import parse_budgets

        try:
            return parse_budgets(self.budgets)
        except ValueError as exc:
            raise ValueError(f"--budgets {exc}") from None


TARGETS = {"scopenet": TrainConfig, "detector": DetectorConfig, "scout": ScoutConfig}  # `scope train --target`
# the module of each target's trainer, whose `train(config, quiet)` runs it
TRAINERS = {"scopenet": "train_policy", "detector": "train_detector", "scout": "train_scout"}


def fields_by_target() -> dict[str, dict[str, dataclasses.Field]]:
    """Hyperparameter name -> {target: its field}: the dataclasses are the single source of
    `scope train`'s options, their defaults and help."""
    fields: dict[str, dict[str, dataclasses.Field]] = {}
    for target, cls in TARGETS.items():
        for fld in dataclasses.fields(cls):
            fields.setdefault(fld.name, {})[target] = fld
    return fields
