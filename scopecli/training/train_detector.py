"""`scope train --target detector`: the aerial-vehicle detector, read top to bottom.

Frames of every sequence (a few dozen, evenly spaced) are held in memory; each step draws
`batch` random views (`augment.random_view`: crop, scale, any rotation, oblique tilt, mirror,
colour, light, compression; with `--paste`, real vehicles of the same sequence cut out of its frames
and pasted in) and takes one AdamW step on a quality focal loss (class score
trained towards the IoU of the predicted box) plus a GIoU box loss. The architecture comes
from `detector_net.ARCHITECTURES` (`--arch`); `--pretrained` starts YOLOX-Nano from a COCO
ONNX file. Each box is learnt at the stride that suits its size (`level_of`); there, points
whose centre lies near the centre of a box and inside it are its positives (FCOS centre
sampling), and a box too small to hold one gets the nearest point. With `--teacher`, each
step also matches a frozen detector's outputs on the same views (`distill_loss`). Writes
`metrics.csv`, `training.png` and a checkpoint per epoch. With `--blend`, the last epoch's
weights are then mixed with the start's (`blend`).
"""

from __future__ import annotations

import csv
import dataclasses
import math
import shutil
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F
from tqdm import tqdm

from scopecli.core.errors import ScopeError
from scopecli.core.truth import FrameTruth, Labelled
from scopecli.data.datasets import open_dataset
from scopecli.sources.frames import read_image
from scopecli.training.augment import Cutout, cut_vehicles, random_view
from scopecli.training.checkpoints import keep_best, load_checkpoint, metrics_and_pyplot, save_checkpoint
from scopecli.training.detector_net import build_detector, load_teacher
from scopecli.training.hyperparameters import DetectorConfig

ALIASES = {"minibus": "van", "vehicle": "car"}  # dataset names -> our classes; other categories are ignored
# Categories that say "a vehicle, not a car" without saying which (HIT-UAV's other_vehicle:
# trucks, buses, box vans, minibuses). Such a box trains whichever of van, truck and bus the
# model already scores highest there: it teaches "vehicle, large" without forcing a class.
NOT_A_CAR = {"other_vehicle", "other vehicle", "others"}
VEHICLES = {"car", "van", "truck", "bus", *NOT_A_CAR}  # what a single `vehicle` class stands for
IGNORE, ANY_LARGE = -1, -2
CENTRE_RADIUS = 2.5  # strides: how far from a box's centre a point may be and still be its positive
LEVEL_SIZE = 8  # a box is learnt at the largest stride its longest side spans this many times
DISTILL_FLOOR = 0.05  # a teacher's score below which its box teaches nothing
CUTOUTS = 2000  # vehicles cut out of each sequence for --paste, at most


def class_of(category: str, classes: tuple[str, ...]) -> int:
    name = ALIASES.get(category.lower(), category.lower())
    if classes == ("vehicle",):
        return 0 if name in VEHICLES else IGNORE
    if name in NOT_A_CAR:
        return ANY_LARGE
    return classes.index(name) if name in classes else IGNORE


def load(data: tuple[str, ...], megapixels: float, classes: tuple[str, ...]) -> list[list[Labelled]]:
    """Per sequence, frames evenly spaced up to `megapixels` of image data; categories that are
    not vehicles (cyclists, pedestrians) become ignore regions, not background."""
    sequences = []
    for root in data:
        for seq in open_dataset(root):
            count = max(1, min(len(seq.truth), int(megapixels * 1e6 / (seq.frames.width * seq.frames.height))))
            picks = np.unique(np.linspace(0, len(seq.truth) - 1, count).round().astype(int))
            frames = []
            for i in picks:
                image = read_image(seq.frames.files[i])
                t = seq.truth[i]
                ids = np.array([class_of(str(c), classes) for c in t.category], np.int64)
                vehicle = ids != IGNORE
                kept = t[vehicle]
                frames.append(Labelled(image, FrameTruth.with_regions(kept.xyxy, kept.ids, kept.data, ids[vehicle],
                                                                      np.concatenate([t.xyxy[~vehicle], t.ignore]))))
            sequences.append(frames)
    return sequences


def validate(checkpoint: Path, frames: list[tuple[np.ndarray, FrameTruth]], tile: int) -> dict[str, float]:
    """AP@0.5 of a checkpoint on the validation frames, through the exported ONNX model and
    `scope detect`'s own detector and tiling (what is chosen is what ships), and the score
    threshold of best F1 there: `scope export-onnx` writes it as the model's `scope.conf`."""
    from scopecli.detectors.onnx import OnnxDetector
    from scopecli.evaluate.metrics import best_f1_threshold, coco_ap, tiled_detections
    from scopecli.training.export import export

    with tempfile.TemporaryDirectory() as tmp:
        model = Path(tmp) / "val.onnx"
        export(checkpoint, model, samples=4)
        found = tiled_detections(OnnxDetector(model, conf=0.01), [image for image, _ in frames], (tile, tile))
    truth = [t for _, t in frames]
    conf, f1 = best_f1_threshold(truth, found)
    return {"val_ap50": round(coco_ap(truth, found)["AP50"], 4), "conf": conf, "val_f1": round(f1, 4)}


def tile_of(cfg: DetectorConfig) -> int:
    """The side of the tile `scope detect` will cut for this detector: `--tile`, else its input."""
    return cfg.tile or cfg.input_size


def draw(sequences: list[list[Labelled]], cfg: DetectorConfig, rng: np.random.Generator,
         cutouts: list[list[Cutout]] | None = None) -> list[Labelled]:
    """A batch of views: a sequence at random (each weighs the same), a frame of it, a view;
    with `cutouts` (per sequence), pasted into at `cfg.paste`."""
    out, shrink = [], cfg.input_size / tile_of(cfg)  # scale 1 stays "as on a tile"
    for _ in range(cfg.batch):
        s = int(rng.integers(len(sequences)))
        f = sequences[s][rng.integers(len(sequences[s]))]
        out.append(random_view(f, cfg.view, rng, (cfg.scale_min * shrink, cfg.scale_max * shrink), cfg.focus,
                               rotate=cfg.rotate, oblique=cfg.oblique, cutouts=cutouts[s] if cutouts else None,
                               paste=cfg.paste))
    return out


def level_of(xyxy: torch.Tensor, strides: torch.Tensor) -> torch.Tensor:
    """Per box, the stride it is learnt at: the largest its longest side spans `LEVEL_SIZE`
    times (stride 8 up to 128 px, 16 up to 256, 32 beyond), else the smallest there is; so
    the points that predict it see context of about its size."""
    levels = torch.unique(strides)
    side = (xyxy[:, 2:] - xyxy[:, :2]).max(1).values
    fits = side[:, None] >= LEVEL_SIZE * levels[None]
    fits[:, 0] = True
    return levels[fits.long().cumsum(1).argmax(1)]


def assign(view: Labelled, points: torch.Tensor, strides: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per prediction point: the index of the box it must predict (-1: background) and
    whether it is ignored."""
    truth = view.truth
    cx, cy = points[:, 0], points[:, 1]
    n = len(cx)
    if not len(truth):
        match = torch.full((n,), -1, dtype=torch.long)
    else:
        b = torch.from_numpy(truth.xyxy)
        at_level = strides[:, None] == level_of(b, strides)[None]
        inside = (cx[:, None] > b[:, 0]) & (cx[:, None] < b[:, 2]) & (cy[:, None] > b[:, 1]) & (cy[:, None] < b[:, 3])
        bcx, bcy = (b[:, 0] + b[:, 2]) / 2, (b[:, 1] + b[:, 3]) / 2
        reach = CENTRE_RADIUS * strides[:, None]
        near = ((cx[:, None] - bcx).abs() < reach) & ((cy[:, None] - bcy).abs() < reach)
        candidate = inside & near & at_level
        distance = ((cx[:, None] - bcx) ** 2 + (cy[:, None] - bcy) ** 2).masked_fill(~at_level, float("inf"))
        candidate[distance.argmin(0), torch.arange(len(b))] = True  # the nearest point of its stride, at least
        area = ((b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]))[None].expand(n, -1)
        cost = torch.where(candidate, area, torch.full_like(area, float("inf")))  # ambiguous point: smallest box
        best = cost.argmin(1)
        match = torch.where(torch.isfinite(cost.min(1).values), best, torch.full_like(best, -1))
    ignored = torch.zeros(n, dtype=torch.bool)
    if len(truth.ignore):
        g = torch.from_numpy(truth.ignore)
        ignored = ((cx[:, None] >= g[:, 0]) & (cx[:, None] <= g[:, 2])
                   & (cy[:, None] >= g[:, 1]) & (cy[:, None] <= g[:, 3])).any(1)
    return match, ignored & (match < 0), torch.from_numpy(truth.class_id)


def giou(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """IoU and generalised IoU of paired xyxy boxes."""
    lt, rb = torch.max(a[:, :2], b[:, :2]), torch.min(a[:, 2:], b[:, 2:])
    inter = (rb - lt).clamp(min=0).prod(1)
    union = (a[:, 2:] - a[:, :2]).prod(1) + (b[:, 2:] - b[:, :2]).prod(1) - inter
    iou = inter / union.clamp(min=1e-6)
    hull = (torch.max(a[:, 2:], b[:, 2:]) - torch.min(a[:, :2], b[:, :2])).prod(1)
    return iou, iou - (hull - union) / hull.clamp(min=1e-6)


def loss_fn(logits: torch.Tensor, xyxy: torch.Tensor, points: torch.Tensor, strides: torch.Tensor, views: list[Labelled],
            classes: tuple[str, ...]) -> tuple[torch.Tensor, dict[str, float]]:
    """`head`'s outputs (logits (B, N, C), boxes (B, N, 4), points, strides) against the views' boxes."""
    large = torch.tensor([classes.index(c) for c in ("van", "truck", "bus") if c in classes] or [0])
    cls_total, box_total, positives = logits.new_zeros(()), logits.new_zeros(()), 0
    for i, view in enumerate(views):
        match, ignored, labels = assign(view, points, strides)
        target = torch.zeros_like(logits[i])
        pos = match >= 0
        if pos.any():
            gt = torch.from_numpy(view.truth.xyxy)[match[pos]]
            iou, g = giou(xyxy[i, pos], gt)
            box_total = box_total + (1 - g).sum()
            cells, owner = pos.nonzero()[:, 0], match[pos]
            cls = labels[owner].clone()
            vague = cls == ANY_LARGE
            if vague.any():  # per box: the large class its points score highest together
                votes = logits.new_zeros(len(view.truth), len(large)).index_add_(0, owner, logits[i, cells][:, large].detach())
                cls[vague] = large[votes.argmax(1)][owner[vague]]
            target[cells, cls] = iou.detach().clamp(min=0.01)
            positives += int(pos.sum())
        # quality focal loss: the score learns how good the box is; easy background fades out
        p = torch.sigmoid(logits[i])
        weight = (p - target).abs().pow(2) * (~ignored)[:, None]
        cls_total = cls_total + (F.binary_cross_entropy_with_logits(logits[i], target, reduction="none") * weight).sum()
    norm = max(positives, 1)
    cls_loss, box_loss = cls_total / norm, 2.0 * box_total / norm
    return cls_loss + box_loss, {"cls_loss": cls_loss.item(), "box_loss": box_loss.item(), "positives": positives / len(views)}


def distill_loss(logits: torch.Tensor, xyxy: torch.Tensor, t_logits: torch.Tensor,
                 t_xyxy: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
    """The model's `head` against a teacher's on the same views: every point's score learns
    the teacher's (quality focal, as the labels' loss), and where the teacher scores above
    `DISTILL_FLOOR` the box learns the teacher's, weighted by that score. Unlike the labels,
    this teaches every point of every view, and what the teacher knows of vehicles the labels
    miss."""
    p, q = torch.sigmoid(t_logits), torch.sigmoid(logits)
    weight = (q - p).abs().pow(2)
    cls = (F.binary_cross_entropy_with_logits(logits, p, reduction="none") * weight).sum() / p.sum().clamp(min=1.0)
    seen = p.max(-1).values
    keep = seen > DISTILL_FLOOR
    _, g = giou(xyxy[keep], t_xyxy[keep])
    box = 2.0 * ((1 - g) * seen[keep]).sum() / seen[keep].sum().clamp(min=1e-6)
    return cls + box, {"distill_cls": cls.item(), "distill_box": box.item()}


def _tensor(views: list[Labelled]) -> torch.Tensor:
    batch = np.stack([v.image[:, :, ::-1] for v in views])  # BGR -> RGB
    return torch.from_numpy(np.ascontiguousarray(batch)).permute(0, 3, 1, 2).float().div_(255.0)


def train(cfg: DetectorConfig, quiet: bool = False) -> Path:
    """Train; returns the final checkpoint's path (with --blend, checkpoints/blend.pt)."""
    out = Path(cfg.output)
    shares = blend_shares(cfg)
    torch.manual_seed(cfg.seed)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    classes = tuple(cfg.classes)
    model = build_detector(cfg.arch, classes, cfg.width, Path(cfg.pretrained) if cfg.pretrained else None)
    start_weights = {k: v.detach().clone() for k, v in model.state_dict().items()}  # what --blend mixes back in
    teacher = load_teacher(Path(cfg.teacher), model) if cfg.teacher else None
    sequences = load(cfg.data, cfg.megapixels_per_sequence, classes)
    if not sequences:
        raise ScopeError("no annotated sequences in --data")
    val = [f for seq in load(cfg.val, cfg.megapixels_per_sequence, classes) for f in seq]
    cutouts = [cut_vehicles(seq, CUTOUTS, np.random.default_rng(cfg.seed)) for seq in sequences] if cfg.paste else None
    (out / "checkpoints").mkdir(parents=True, exist_ok=True)  # once the model and the data are good: no empty run folder
    best = -1.0
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    total = cfg.epochs * cfg.steps_per_epoch
    warmup = min(200, total // 10)
    schedule = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda k: min(1.0, (k + 1) / max(warmup, 1)) * 0.5 * (1 + math.cos(math.pi * min(k, total) / total)))
    start, wall, seen = 0, 0.0, {"steps": 0, "views": 0}
    if cfg.resume:
        ckpt = load_checkpoint(Path(cfg.resume), "--resume", ("detector",))
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        schedule.load_state_dict(ckpt["schedule"])
        start, wall, best = ckpt["epoch"], ckpt["wall"], ckpt.get("best_val_ap50", -1.0)
        # what it has trained on so far, with the batch it had (a resumed run may change it)
        done = ckpt["epoch"] * ckpt["config"]["steps_per_epoch"]
        seen = {"steps": ckpt.get("steps", done), "views": ckpt.get("views", done * ckpt["config"]["batch"])}
    rng = np.random.default_rng(cfg.seed + start)
    metrics_file = out / "metrics.csv"
    path = Path(cfg.resume) if cfg.resume else None
    # views for the next step are drawn on a thread while this one trains (OpenCV frees the GIL)
    with open(metrics_file, "a", newline="") as log, ThreadPoolExecutor(1) as pool:
        writer = None
        pending = pool.submit(draw, sequences, cfg, rng, cutouts)
        bar = tqdm(total=total, initial=start * cfg.steps_per_epoch, unit="step", disable=quiet)
        for epoch in range(start, cfg.epochs):
            model.train()
            t0, sums = time.perf_counter(), {"loss": 0.0, "cls_loss": 0.0, "box_loss": 0.0, "positives": 0.0}
            if teacher is not None:
                sums |= {"distill_cls": 0.0, "distill_box": 0.0}
            for _ in range(cfg.steps_per_epoch):
                views, pending = pending.result(), pool.submit(draw, sequences, cfg, rng, cutouts)
                x = _tensor(views)
                logits, xyxy, points, strides = model.head(x)
                loss, parts = loss_fn(logits, xyxy, points, strides, views, classes)
                if teacher is not None:
                    with torch.no_grad():
                        t_logits, t_xyxy, _, _ = teacher.head(x)
                    extra, more = distill_loss(logits, xyxy, t_logits, t_xyxy)
                    loss, parts = loss + cfg.distill * extra, parts | more
                if not torch.isfinite(loss):
                    raise ScopeError(f"training diverged in epoch {epoch + 1} (loss {loss.item()}); nothing saved for it; "
                                     f"resume from the last checkpoint in {out / 'checkpoints'} with a lower --lr")
                optimizer.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
                optimizer.step()
                schedule.step()
                for k, v in {"loss": loss.item(), **parts}.items():
                    sums[k] += v / cfg.steps_per_epoch
                bar.update()
                bar.set_postfix(epoch=epoch + 1, loss=f"{loss.item():.3f}")
            seconds = time.perf_counter() - t0
            wall += seconds
            seen = {"steps": seen["steps"] + cfg.steps_per_epoch, "views": seen["views"] + cfg.steps_per_epoch * cfg.batch}
            row = {"epoch": epoch + 1, **{k: round(v, 5) for k, v in sums.items()},
                   "lr": f"{schedule.get_last_lr()[0]:.2e}", "views_per_s": round(cfg.batch * cfg.steps_per_epoch / seconds, 1)}
            path = _save(out, model, optimizer, schedule, cfg, epoch + 1, wall, seen, best)
            if val:
                measured = validate(path, val, tile_of(cfg))
                row["val_ap50"] = measured["val_ap50"]
                path = _save(out, model, optimizer, schedule, cfg, epoch + 1, wall, seen, max(best, row["val_ap50"]),
                             measured)
                best = keep_best(out, path, row["val_ap50"], best)
            if writer is None:
                writer = csv.DictWriter(log, row.keys())
                if metrics_file.stat().st_size == 0:
                    writer.writeheader()
            writer.writerow(row)
            log.flush()
        bar.close()
    plot(metrics_file, out / "training.png")
    if shares:
        return blend(out, model, start_weights, path, shares, val, tile_of(cfg),
                     lambda name, validation, share: _save(out, model, optimizer, schedule, cfg, cfg.epochs, wall, seen,
                                                           best, validation, name, {"blend": share}))
    return path


def blend_shares(cfg: DetectorConfig) -> list[float]:
    """`--blend 0.25,0.5,0.75` as shares in (0, 1), checked before any work: a mix needs the
    start it mixes in (`--pretrained`) and the frames that choose it (`--val`)."""
    if not cfg.blend:
        return []
    try:
        shares = [float(v) for v in cfg.blend.split(",") if v.strip()]
    except ValueError:
        shares = []
    if not shares or not all(0 < v < 1 for v in shares):
        raise ScopeError(f"--blend {cfg.blend}: comma-separated shares of the fine-tuned weights, each in (0, 1), "
                         "e.g. 0.25,0.5,0.75")
    if not cfg.pretrained or not cfg.val:
        raise ScopeError("--blend mixes the fine-tuned weights with the --pretrained start's and chooses the mix on "
                         "--val: give both")
    return shares


def blend(out: Path, model: torch.nn.Module, start: dict[str, torch.Tensor], last: Path, shares: list[float],
          val: list[tuple[np.ndarray, FrameTruth]], tile: int, save) -> Path:
    """WiSE-FT (Wortsman et al., 2022): the last epoch's weights w mixed with the start's w0 as
    w0 + share x (w - w0), each mix scored on the validation frames like an epoch; the best,
    the unmixed last epoch among them (the first of equals stays), copied to
    checkpoints/blend.pt, the scores to blend.csv. A fine-tune and its start lie in one basin
    of the loss (no ridge between them), so the mixes are working networks too, and a mix
    keeps some of what the start knew and the fine-tune forgot. Measured on the shipped
    detector fine-tuned with pasted vehicles and twice the thermal frames (README,
    "Detectors"): the last epoch alone loses 3x vehicles (0.783 against 0.800) where the
    0.75 mix keeps them (0.801) and keeps most of the fine-tune's gain on half-size ones
    (0.818 against 0.822; the start 0.789). Its buses and whole frames of real 1080p
    footage were still lost, so it did not ship."""
    tuned = load_checkpoint(last, "checkpoint", ("detector",))
    scores, paths = {1.0: tuned["validation"]["val_ap50"]}, {1.0: last}
    for share in shares:
        model.load_state_dict({k: torch.lerp(start[k], w, share) if w.is_floating_point() else w
                               for k, w in tuned["model"].items()})
        measured = validate(save(f"blend-{share:g}", None, share), val, tile)
        paths[share], scores[share] = save(f"blend-{share:g}", measured, share), measured["val_ap50"]
    chosen = max(scores, key=scores.get)
    shutil.copyfile(paths[chosen], out / "checkpoints" / "blend.pt")
    with open(out / "blend.csv", "w", newline="") as f:
        csv.writer(f).writerows([("share", "val_ap50", "chosen"), *((s, scores[s], int(s == chosen)) for s in scores)])
    return out / "checkpoints" / "blend.pt"


def _save(out: Path, model: torch.nn.Module, optimizer, schedule, cfg: DetectorConfig, epoch: int, wall: float,
          seen: dict[str, int], best: float, validation: dict | None = None, name: str = "",
          extra: dict | None = None) -> Path:
    """An epoch's checkpoint, which last.json points at; or, `name`d, another (a --blend mix)."""
    ckpt = {"kind": "detector", "model": model.state_dict(), "optimizer": optimizer.state_dict(),
            "schedule": schedule.state_dict(), "epoch": epoch, "wall": wall, **seen, "config": dataclasses.asdict(cfg),
            "best_val_ap50": best, "validation": validation or {},
            "arch": cfg.arch, "classes": list(model.classes), "width": cfg.width, "input_size": cfg.input_size,
            "tile": tile_of(cfg), "date": time.strftime("%Y-%m-%d"), **(extra or {})}
    return save_checkpoint(out, name or f"epoch-{epoch:04d}", ckpt, None if name else {"epoch": epoch})


def plot(metrics: Path, target: Path) -> None:
    """Losses per epoch (with --teacher, its two parts too), and with --val the validation AP."""
    rows, plt = metrics_and_pyplot(metrics)
    if not rows:
        return
    epochs = [int(r["epoch"]) for r in rows]
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    for k in ("loss", "cls_loss", "box_loss", "distill_cls", "distill_box"):  # the last two with --teacher
        if k in rows[0]:
            ax.plot(epochs, [float(r[k]) for r in rows], label=k)
    ax.set(xlabel="epoch", ylabel="loss", yscale="log")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left")
    if rows[0].get("val_ap50"):  # with --val: what the best checkpoint is chosen by
        val = ax.twinx()
        val.plot(epochs, [float(r["val_ap50"]) for r in rows], color="black", linestyle="--", label="val AP@0.5")
        val.set(ylabel="validation AP@0.5", ylim=(0, 1))
        val.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(target)
    plt.close(fig)
