"""`scope train`: synchronous advantage actor-critic (A2C) with an LSTM, read top to bottom.

Environments (`env.ScopeEnv`, ground-truth tracking) run in gymnasium's sub-process vector
env; every update collects `num_steps` steps from each of `num_envs` environments, then takes
one RMSProp step on policy loss + value_coef * value loss - entropy_coef * entropy +
aux_coef * (count regression losses) + tile_coef * (per-tile "untracked object here" loss).
The LSTM state carries across rollouts and is reset where an episode ends. Optional warm
starts, in this order: the perception warm start (supervised tile logits on random frames),
then oracle imitation for the first updates. With --freeze-perception the convolutions stay
as the warm start left them and the update reuses the rollout's features: no backward pass
through the convolutions, several times faster updates. Writes `metrics.csv`,
`training.png`, and checkpoints.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from torch.distributions import Categorical
from tqdm import tqdm

from scopecli.core.errors import ScopeError
from scopecli.core.grid import TileGrid, input_scale, parse_grid, parse_size
from scopecli.core.shipped import TRUNK, shipped_model
from scopecli.data.datasets import open_dataset
from scopecli.data.ideal import SizeRecall, tile_counts
from scopecli.policies import observation
from scopecli.sources.frames import read_image
from scopecli.training.checkpoints import keep_best, load_checkpoint, metrics_and_pyplot, save_checkpoint
from scopecli.training.env import ScopeEnv, build_stages
from scopecli.training.hyperparameters import TrainConfig
from scopecli.training.policy_net import ScopeNet, centre_cells, focal_loss


def _make_env(cfg: TrainConfig, recall: SizeRecall | None):
    """Runs in each sub-process: the cached stages are memory-mapped, not decoded again."""

    def thunk() -> gym.Env:
        stages = _stages(cfg)
        return ScopeEnv(stages, cfg.reward, None if cfg.zoom_cost < 0 else cfg.zoom_cost, cfg.containment, recall)

    return thunk


ZOOM_RECALL_FRAMES = 8  # frames per training sequence on which the detector's recall is measured


def zoom_recall(choice: str, seqs: list) -> SizeRecall | None:
    """`--zoom-recall`: None (ideal zooms), or the named detector's recall by object size,
    measured as `scope detect` runs it (auto-grid tiles, its own threshold) on frames evenly
    spaced through each training sequence: the footage the policy learns on."""
    if choice == "ideal":
        return None
    from scopecli.detectors.onnx import OnnxDetector
    from scopecli.evaluate.metrics import recall_by_size, tiled_detections
    from scopecli.pipeline import GridSpec

    path = shipped_model(option="--zoom-recall") if choice == "shipped" else Path(choice)
    if not path.is_file():
        raise ScopeError(f"--zoom-recall {choice}: no such detector model (or 'shipped', 'ideal')")
    detector = OnnxDetector(path)
    truth, found, scales = [], [], []
    for seq in seqs:
        for i in np.unique(np.linspace(0, len(seq.truth) - 1, ZOOM_RECALL_FRAMES).round().astype(int)):
            image = read_image(seq.frames.files[i])
            grid = GridSpec(tile=detector.tile).build(image.shape[1], image.shape[0], seq.name, check=False)
            truth.append(seq.truth[i])
            found += tiled_detections(detector, [image], detector.tile)
            scales.append(input_scale(*grid.tile_size, detector.size))
    table = recall_by_size(truth, found, scales, detector.conf)
    try:
        return SizeRecall(table["edges_px"], table["recall"], max(detector.size), table["boxes"])
    except ValueError as exc:
        raise ScopeError(f"--zoom-recall {path}: cannot measure its recall on --data ({exc}); use 'ideal'") from None


def _sequences(cfg: TrainConfig) -> list:
    cats = [c for c in cfg.categories.split(",") if c]
    return [s.select(cats or None) for d in cfg.data for s in open_dataset(d)]


def _stages(cfg: TrainConfig, seqs: list | None = None):
    rows, cols = parse_grid(cfg.grid)
    return build_stages(seqs if seqs is not None else _sequences(cfg), parse_size(cfg.obs_size), rows, cols, cfg.overlap,
                        cfg.quadrants, Path(cfg.output) / "cache")


def _tensor(obs: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(obs)).permute(0, 3, 1, 2).float().div_(255.0)


@dataclass
class Running:
    """What carries over from one rollout to the next: the environments' last step and the
    LSTM state, and the rewards of episodes as they finish."""

    obs: np.ndarray
    info: dict
    done: np.ndarray
    h: torch.Tensor
    c: torch.Tensor
    episode_reward: np.ndarray
    finished: list[float] = field(default_factory=list)

    @property
    def counts(self) -> np.ndarray:
        return np.stack([self.info["objects"], self.info["tracked"]], 1).astype(np.float32)

    @property
    def oracle(self) -> np.ndarray:
        return np.asarray(self.info["oracle"], np.int64)


@dataclass
class Rollout:
    """T steps of N environments, and the discounted returns of their rewards."""

    state0: tuple[torch.Tensor, torch.Tensor]  # the LSTM state the rollout started from
    obs: np.ndarray  # [T, N, H, W, 3]
    actions: torch.Tensor  # [T, N]
    rewards: torch.Tensor
    starts: torch.Tensor  # 1 where an episode starts at this step (the LSTM state is reset)
    counts: torch.Tensor  # [T, N, 2]: objects in view, objects tracked
    untracked: torch.Tensor  # [T, N, tiles]: untracked objects per tile
    oracle: torch.Tensor  # [T, N]: the oracle's action
    seen: list  # the perception outputs, reused by the update when perception is frozen
    returns: torch.Tensor | None = None


def collect(model: ScopeNet, envs: gym.vector.VectorEnv, run: Running, cfg: TrainConfig, update: int,
            rng: np.random.Generator, out: Path) -> Rollout:
    """Act for cfg.num_steps steps in every environment (no gradients), then bootstrap the
    returns from the value of the state reached."""
    T, N = cfg.num_steps, cfg.num_envs
    tiles = _untracked(run.info).shape[1]
    r = Rollout((run.h.clone(), run.c.clone()), np.zeros((T, N, *run.obs.shape[1:]), np.uint8),
                torch.zeros(T, N, dtype=torch.long), torch.zeros(T, N), torch.zeros(T, N), torch.zeros(T, N, 2),
                torch.zeros(T, N, tiles), torch.zeros(T, N, dtype=torch.long), [])
    terminals = torch.zeros(T, N)
    imitating = update < cfg.imitation_updates
    with torch.no_grad():
        for t in range(T):
            r.obs[t], r.starts[t], r.counts[t] = run.obs, torch.from_numpy(run.done), torch.from_numpy(run.counts)
            r.untracked[t] = torch.from_numpy(_untracked(run.info))
            r.oracle[t] = torch.from_numpy(run.oracle)
            keep = 1.0 - torch.from_numpy(run.done)[None, :, None]
            r.seen.append(model.perceive(_tensor(run.obs)))
            logits, _, run.h, run.c, _ = model.act(*r.seen[-1], run.h * keep, run.c * keep)
            if not torch.isfinite(logits).all():
                raise _diverged(update, "policy output", out)
            action = Categorical(logits=logits).sample()
            if imitating:  # the oracle drives, less and less, so the policy also sees its own mistakes
                follow = rng.random(N) < 1 - update / cfg.imitation_updates
                action = torch.where(torch.from_numpy(follow), r.oracle[t], action)
            run.obs, reward, terminated, truncated, run.info = envs.step(action.numpy())
            run.done = (terminated | truncated).astype(np.float32)
            r.actions[t], r.rewards[t] = action, torch.from_numpy(reward.astype(np.float32))
            terminals[t] = torch.from_numpy(run.done)
            run.episode_reward += reward
            for i in np.flatnonzero(run.done):
                run.finished.append(run.episode_reward[i])
                run.episode_reward[i] = 0
        keep = 1.0 - torch.from_numpy(run.done)[None, :, None]
        _, next_value, _, _, _ = model(_tensor(run.obs), run.h * keep, run.c * keep)
        r.returns = discounted_returns(r.rewards, terminals, next_value[:, 0], cfg.gamma)
    return r


def discounted_returns(rewards: torch.Tensor, terminals: torch.Tensor, bootstrap: torch.Tensor, gamma: float) -> torch.Tensor:
    """G_t = r_t + gamma * G_{t+1}, cut where an episode ends, from the value after the last step."""
    returns = torch.zeros_like(rewards)
    running = bootstrap
    for t in reversed(range(len(rewards))):
        running = rewards[t] + gamma * running * (1.0 - terminals[t])
        returns[t] = running
    return returns


def losses(model: ScopeNet, r: Rollout, cfg: TrainConfig, imitating: bool) -> dict[str, torch.Tensor]:
    """A2C's losses, with gradients through the rollout from the state it started in: policy
    gradient (or cross-entropy to the oracle while imitating), value, entropy, and the
    auxiliary heads (object counts, which tiles hold untracked objects)."""
    T, N = r.actions.shape
    hh, cc = r.state0
    logits_all, values_all, counts_all, tiles_all = [], [], [], []
    for t in range(T):
        keep = (1.0 - r.starts[t])[None, :, None]
        x, tiles = r.seen[t] if cfg.freeze_perception else model.perceive(_tensor(r.obs[t]))
        logits, value, hh, cc, pred = model.act(x, tiles, hh * keep, cc * keep)
        logits_all.append(logits), values_all.append(value[:, 0]), counts_all.append(pred), tiles_all.append(tiles)
    logits, values = torch.stack(logits_all), torch.stack(values_all)
    dist = Categorical(logits=logits)
    advantage = r.returns - values
    weight = advantage.detach()
    if cfg.normalize_advantages:
        weight = (weight - weight.mean()) / (weight.std() + 1e-8)
    policy_loss = -(dist.log_prob(r.actions) * weight).mean()
    if imitating:
        policy_loss = torch.nn.functional.cross_entropy(logits.reshape(T * N, -1), r.oracle.reshape(-1))
    value_loss = advantage.pow(2).mean()
    entropy = dist.entropy().mean()
    pred = torch.stack(counts_all)
    targets = torch.log1p(r.counts[..., : pred.shape[-1]])  # counts span 0..hundreds: regress log(1+n)
    aux_loss = (pred - targets).pow(2).mean() if pred.shape[-1] else torch.zeros(())
    tile_loss = torch.nn.functional.binary_cross_entropy_with_logits(torch.stack(tiles_all), (r.untracked > 0).float())
    loss = (policy_loss + cfg.value_coef * value_loss - cfg.entropy_coef * entropy + cfg.aux_coef * aux_loss
            + cfg.tile_coef * tile_loss)
    count_mae = (pred.detach() - targets).abs().mean() if pred.shape[-1] else torch.zeros(())
    return {"loss": loss, "policy_loss": policy_loss, "value_loss": value_loss, "entropy": entropy,
            "aux_loss": aux_loss, "tile_loss": tile_loss, "count_mae": count_mae,
            "probs": dist.probs.detach().mean((0, 1))}


def metrics_row(update: int, env_steps: int, steps_per_s: float, r: Rollout, run: Running,
                lost: dict[str, torch.Tensor]) -> dict[str, object]:
    """One line of metrics.csv."""
    return {"update": update, "env_steps": env_steps, "steps_per_s": round(steps_per_s, 1),
            "reward_per_step": round(float(r.rewards.mean()), 4),
            "episode_reward": round(float(np.mean(run.finished[-10:])), 2) if run.finished else "",
            **{k: round(lost[k].item(), 5) for k in ("policy_loss", "value_loss", "entropy", "aux_loss", "tile_loss")},
            "count_mae": round(float(lost["count_mae"]), 4),
            **{f"p_a{k}": round(float(p), 4) for k, p in enumerate(lost["probs"].numpy())}}


def train(cfg: TrainConfig, quiet: bool = False) -> Path:
    """Train; returns the final checkpoint's path."""
    out = Path(cfg.output)
    torch.manual_seed(cfg.seed)
    # RMSProp's running averages drift into subnormal floats over long runs (a third of them
    # after 1000 updates here); CPUs compute on those far slower. Flushing them costs nothing.
    torch.set_flush_denormal(True)
    if cfg.threads:
        # On a quiet machine torch's default (a thread per core) is fastest; where other jobs
        # hold cores, its OpenMP barriers stall and --threads 1 keeps updates steady.
        torch.set_num_threads(cfg.threads)
    obs_size, (rows, cols) = parse_size(cfg.obs_size), parse_grid(cfg.grid)
    model = ScopeNet(1 + rows * cols, obs_size, cfg.model, grid=(rows, cols, cfg.overlap))
    if cfg.trunk or model.variant == "D":  # before the data: a wrong --trunk fails in seconds, not minutes
        _load_trunk(model, Path(cfg.trunk) if cfg.trunk else shipped_model(TRUNK, "--trunk"))
    seqs = _sequences(cfg)
    recall = zoom_recall(cfg.zoom_recall, seqs)
    (out / "checkpoints").mkdir(parents=True, exist_ok=True)  # once the trunk and the data are good: no empty run folder
    if recall is not None:
        (out / "zoom_recall.json").write_text(json.dumps(recall.table()) + "\n")
    val = [s for d in cfg.val for s in open_dataset(d)]
    stages = _stages(cfg, seqs)  # decode once here; the workers memory-map the cache
    sequences = tuple(s.name for s in seqs)  # recorded in checkpoints and the exported model's metadata
    frozen = {id(p) for p in model.perception_parameters()} if cfg.freeze_perception else set()
    trained = [p for p in model.parameters() if id(p) not in frozen]
    optimizer = torch.optim.RMSprop(trained, lr=cfg.lr, alpha=cfg.alpha, eps=cfg.eps)
    start, env_steps, wall, best = 0, 0, 0.0, -np.inf
    if cfg.resume:
        ckpt = load_checkpoint(Path(cfg.resume), "--resume")
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        start, env_steps, wall = ckpt["update"], ckpt["env_steps"], ckpt["wall"]
        best = ckpt.get("best_val_gain", -np.inf)
    elif cfg.perception_steps:
        wall = perception_warm_start(model, stages, cfg, np.random.default_rng(cfg.seed), quiet)
    if cfg.freeze_perception:
        for part in model.perception_modules():
            part.eval()  # batch norm keeps the statistics the warm start gathered
            part.requires_grad_(False)
    envs = gym.vector.AsyncVectorEnv([_make_env(cfg, recall) for _ in range(cfg.num_envs)],
                                     autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)

    obs, info = envs.reset(seed=cfg.seed)  # sub-environment i is seeded cfg.seed + i
    run = Running(obs, info, np.zeros(cfg.num_envs, np.float32), *model.initial_state(cfg.num_envs),
                  np.zeros(cfg.num_envs))
    rng = np.random.default_rng(cfg.seed)
    metrics_file = out / "metrics.csv"
    writer = None
    with contextlib.closing(envs), open(metrics_file, "a", newline="") as log:
        bar = tqdm(range(start, cfg.updates), initial=start, total=cfg.updates, unit="update", disable=quiet)
        t0 = time.perf_counter()
        for update in bar:
            rollout = collect(model, envs, run, cfg, update, rng, out)
            lost = losses(model, rollout, cfg, imitating=update < cfg.imitation_updates)
            if not torch.isfinite(lost["loss"]):
                raise _diverged(update, f"loss {lost['loss'].item()}", out)
            optimizer.zero_grad()
            lost["loss"].backward()
            torch.nn.utils.clip_grad_norm_(trained, cfg.max_grad_norm)
            optimizer.step()

            env_steps += cfg.num_steps * cfg.num_envs
            elapsed = wall + time.perf_counter() - t0
            speed = cfg.num_steps * cfg.num_envs * (update + 1 - start) / (elapsed - wall)
            row = metrics_row(update + 1, env_steps, speed, rollout, run, lost)
            if writer is None:
                writer = csv.DictWriter(log, row.keys())
                if metrics_file.stat().st_size == 0:
                    writer.writeheader()
            writer.writerow(row)
            if (update + 1) % 10 == 0:
                log.flush()  # readable while training runs
            bar.set_postfix(sps=row["steps_per_s"], r=row["reward_per_step"], skip=f"{row['p_a0']:.2f}")
            if (update + 1) % cfg.checkpoint_every == 0 or update + 1 == cfg.updates:
                log.flush()
                saved = dict(model=model, optimizer=optimizer, cfg=cfg, update=update + 1, env_steps=env_steps, wall=elapsed,
                             obs_size=obs_size, sequences=sequences)
                path = _save(out, **saved, best=best)
                if val:
                    gain = validate(path, val, cfg)
                    path = _save(out, **saved, best=max(best, gain), validation={"val_gain": gain})
                    best = keep_best(out, path, gain, best)
                    with open(out / "validation.csv", "a") as f:
                        f.write(f"{update + 1},{gain:.4f}\n")
    plot(metrics_file, out / "training.png")
    return path if cfg.updates > start else Path(cfg.resume)


def perception_warm_start(model: ScopeNet, stages: list, cfg: TrainConfig, rng: np.random.Generator,
                          quiet: bool = False) -> float:
    """Supervised warm start of the convolutions, before any rollout: random frames with a
    random share of their objects marked as tracked; the tile head learns which tiles hold
    unmarked objects (model D also, per cell, where their centres are). Independent frames
    teach this far faster than rollouts, whose batches are a few runs of near-identical
    consecutive frames. Logs `perception.csv`; returns the seconds it took."""
    t0 = time.perf_counter()
    optimizer = torch.optim.Adam(model.perception_parameters(), lr=cfg.perception_lr)
    model.train()
    with open(Path(cfg.output) / "perception.csv", "w", newline="") as log:
        writer = csv.writer(log)
        writer.writerow(["step", "loss"])
        for step in tqdm(range(cfg.perception_steps), unit="step", desc="perception", disable=quiet):
            loss = _perception_step(model, optimizer, stages, cfg, rng)
            if not torch.isfinite(loss):
                raise _diverged(step, "perception loss", Path(cfg.output))
            writer.writerow([step + 1, round(loss.item(), 5)])
            if (step + 1) % 50 == 0:
                log.flush()  # readable while training runs
    return time.perf_counter() - t0


def _perception_step(model: ScopeNet, optimizer: torch.optim.Optimizer, stages: list, cfg: TrainConfig,
                     rng: np.random.Generator) -> torch.Tensor:
    """One batch: the tile loss (does tile k hold an untracked object?), plus for model D the
    focal loss of its cells against the untracked objects' centres."""
    obs, targets, centres = [], [], []
    for _ in range(cfg.perception_batch):
        stage = stages[rng.integers(len(stages))]
        t = int(rng.integers(len(stage.truth)))
        truth = stage.truth[t]
        share = 1.0 if rng.random() < 0.3 else rng.uniform(0.3, 1.0)  # often all tracked but a few
        held = rng.random(len(truth.ids)) < share
        obs.append(observation.draw_marks(np.array(stage.frames[t]), truth.xyxy[held], stage.letterbox))
        targets.append(tile_counts(truth.xyxy[~held], stage.grid.tiles, cfg.containment) > 0)
        untracked = truth.xyxy[~held]
        centres.append(centre_cells(stage.letterbox.points((untracked[:, :2] + untracked[:, 2:]) / 2), obs[-1].shape[1::-1]))
    _, logits, cells = model.perceive_cells(_tensor(np.stack(obs)))
    loss = torch.nn.functional.binary_cross_entropy_with_logits(logits, torch.from_numpy(np.stack(targets)).float())
    if cells is not None:  # model D: also where, to the cell
        loss = loss + focal_loss(cells, torch.from_numpy(np.stack(centres)))
    if torch.isfinite(loss):
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return loss.detach()


def _load_trunk(model: ScopeNet, path: Path) -> None:
    if model.variant != "D":
        raise ScopeError(f"--trunk {path}: only model D has a detector trunk (this run trains model {model.variant})")
    ckpt = load_checkpoint(path, "--trunk", ("detector",))
    try:
        model.load_trunk(ckpt["model"])
    except (RuntimeError, KeyError) as exc:
        raise ScopeError(f"--trunk {path}: its detector does not fit model D ({str(exc).splitlines()[0][:120]})") from None


def _untracked(info: dict) -> np.ndarray:
    """Per environment and tile, whether untracked objects are there (vector envs stack the
    per-env arrays into an object array)."""
    return np.stack(list(info["untracked_tiles"])).astype(np.float32)


def _diverged(update: int, what: str, out: Path) -> ScopeError:
    """The NaN guard: stop with a message rather than save a broken model."""
    return ScopeError(f"training diverged at update {update + 1} ({what} not finite); nothing saved for it; "
                      f"resume from the last checkpoint in {out / 'checkpoints'} with a lower --lr")


def validate(checkpoint: Path, seqs: list, cfg: TrainConfig) -> float:
    """How much recall a checkpoint adds over a fixed schedule at the same compute: on each
    validation sequence, its ideal-detector recall (the policy alone, no floor, at the
    training containment) minus round-robin's at the key-frame ratio it used; the mean over
    sequences. Measured through the exported ONNX model, as `scope eval` would."""
    from scopecli.evaluate.runs import ideal_recall
    from scopecli.policies.schedules import RoundRobin
    from scopecli.policies.scopenet import ScopeNetPolicy
    from scopecli.training.export import export

    rows, cols = parse_grid(cfg.grid)
    gains = []
    with tempfile.TemporaryDirectory() as tmp:
        model = Path(tmp) / "val.onnx"
        export(checkpoint, model, samples=4)
        for seq in seqs:
            grid = TileGrid(seq.frames.width, seq.frames.height, rows, cols, cfg.overlap)
            mine = ideal_recall(seq, lambda world: ScopeNetPolicy(model), grid, parse_size(cfg.obs_size), (cfg.containment,))
            every = max(1, round(1 / max(mine.keyframe_ratio, 1e-6)))
            fixed = ideal_recall(seq, lambda world, every=every: RoundRobin(every), grid, thresholds=(cfg.containment,))
            gains.append(mine.recall[cfg.containment] - fixed.recall[cfg.containment])
    return float(np.mean(gains))


def _save(out: Path, model: ScopeNet, optimizer, cfg: TrainConfig, update: int, env_steps: int, wall: float,
          obs_size: tuple[int, int], sequences: tuple[str, ...] = (), best: float = -np.inf,
          validation: dict | None = None) -> Path:
    ckpt = {"model": model.state_dict(), "optimizer": optimizer.state_dict(), "update": update, "env_steps": env_steps,
            "wall": wall, "config": dataclasses.asdict(cfg), "obs_size": obs_size, "variant": cfg.model,
            "actions": model.policy.out_features, "date": time.strftime("%Y-%m-%d"), "sequences": list(sequences),
            "best_val_gain": float(best), "validation": validation or {}}
    return save_checkpoint(out, f"update-{update:07d}", ckpt, {"update": update})


def plot(metrics: Path, target: Path) -> None:
    """Action probabilities, reward and losses over training, as in the thesis's figures."""
    rows, plt = metrics_and_pyplot(metrics)
    if not rows:
        return
    steps = [int(r["env_steps"]) for r in rows]
    fig, axes = plt.subplots(3, 1, figsize=(7, 8), dpi=100, sharex=True)
    for k in sorted(key for key in rows[0] if key.startswith("p_a")):
        axes[0].plot(steps, [float(r[k]) for r in rows], label="skip" if k == "p_a0" else f"tile {int(k[3:])}")
    axes[0].set(ylabel="action probability")
    axes[0].legend(fontsize=7, ncol=4)
    axes[1].plot(steps, [float(r["reward_per_step"]) for r in rows])
    axes[1].set(ylabel="reward per step")
    for k in ("policy_loss", "value_loss", "entropy", "aux_loss", "tile_loss"):
        axes[2].plot(steps, [float(r[k]) for r in rows], label=k)
    axes[2].set(ylabel="loss (symmetric log)", xlabel="environment steps", yscale="symlog")  # value spikes dwarf the rest
    axes[2].legend(fontsize=7)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(target)
    plt.close(fig)
