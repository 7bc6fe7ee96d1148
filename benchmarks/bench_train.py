"""Training throughput and policy latency on this machine (targets in brackets).

1. Environment steps per second of `scope train` (8 sub-process environments + the A2C
   learner together) at 320x180 [>= 100] and 640x360 [>= 25], and each part alone, to show
   what dominates.
   Model C trains end to end; model D (the shipped policy's) as shipped, with its
   perception frozen after the warm start.
2. ONNX ScopeNet latency at 640x360 on one core [<= 10 ms], fp32 and fp16 weights, per model.

    python benchmarks/bench_train.py [--updates 30] [--learner-threads 1,2] [--models C,D]
"""

from __future__ import annotations

import argparse
import csv
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import onnxruntime as ort
import torch

from scopecli.data.datasets import open_dataset
from scopecli.data.synth import ProceduralScene, write_visdrone
from scopecli.training.detector_net import VehicleNet
from scopecli.training.env import ScopeEnv, build_stages
from scopecli.training.export import export
from scopecli.training.hyperparameters import TrainConfig
from scopecli.training.policy_net import ScopeNet
from scopecli.training.train_policy import _save, train


def env_only(data: Path, size: tuple[int, int], steps: int = 400) -> float:
    stages = build_stages(open_dataset(data), size, cache=data / "cache")
    envs = gym.vector.AsyncVectorEnv([lambda: ScopeEnv(stages) for _ in range(8)],
                                     autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    envs.reset(seed=0)
    t = time.perf_counter()
    for _ in range(steps // 8):
        envs.step(envs.action_space.sample())
    rate = steps / (time.perf_counter() - t)
    envs.close()
    return rate


def learner_only(size: tuple[int, int], variant: str, frozen: bool, repeats: int = 5) -> float:
    """The learner's share of one update: the rollout's forward passes, then the update (which
    with frozen perception reuses the rollout's features)."""
    model = ScopeNet(7, size, variant)
    opt = torch.optim.RMSprop(model.parameters(), lr=7e-4)
    x = torch.rand(8, 8, 3, size[1], size[0])
    t = time.perf_counter()
    for _ in range(repeats):
        with torch.no_grad():
            h, c = model.initial_state(8)
            seen = [model.perceive(x[s]) for s in range(8)]
            for s in range(8):
                _, _, h, c, _ = model.act(*seen[s], h, c)
        h, c = model.initial_state(8)
        loss = 0
        for s in range(8):
            logits, value, h, c, counts = model.act(*(seen[s] if frozen else model.perceive(x[s])), h, c)
            loss = loss + logits.sum() + value.sum() + counts.sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return 64 * repeats / (time.perf_counter() - t)


def onnx_latency(size: tuple[int, int], variant: str, tmp: Path, fp16: bool) -> tuple[float, float, float]:
    model = ScopeNet(7, size, variant)
    cfg = TrainConfig(data=("synthetic",), obs_size=f"{size[0]}x{size[1]}", model=variant)
    ckpt = _save(tmp, model, torch.optim.RMSprop(model.parameters()), cfg, 0, 0, 0.0, size)
    path = tmp / f"policy-{variant}-{fp16}.onnx"
    parity = export(ckpt, path, fp16)
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    x = np.random.rand(1, 3, size[1], size[0]).astype(np.float32)
    h = np.zeros((1, 1, model.hidden), np.float32)
    for _ in range(5):
        session.run(None, {"observation": x, "h0": h, "c0": h})
    times = []
    for _ in range(50):
        t = time.perf_counter()
        session.run(None, {"observation": x, "h0": h, "c0": h})
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1000), path.stat().st_size / 1e6, parity.max_abs_diff


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=30)
    parser.add_argument("--learner-threads", default="0", help="learner thread counts to compare (0: the default)")
    parser.add_argument("--models", default="C,D", help="ScopeNet variants to compare")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        write_visdrone(tmp / "data", "bench", ProceduralScene(1920, 1080, 80, seed=1, roads=True, trees=4, frames_hint=60), 60,
                       video=False)
        models = args.models.split(",")
        trunk = tmp / "trunk.pt"  # model D's frozen detector trunk: its weights do not change the cost
        torch.save({"kind": "detector", "model": VehicleNet().state_dict()}, trunk)
        print("| model | observation | learner threads | train steps/s (8 envs + learner) | envs alone steps/s | "
              "learner alone steps/s |")
        print("|---|---|---|---|---|---|")
        for variant in models:
            frozen = variant == "D"
            for size in ((320, 180), (640, 360)):
                name = f"{size[0]}x{size[1]}"
                for threads in (int(t) for t in args.learner_threads.split(",")):
                    out = tmp / f"run-{variant}-{name}-{threads}"
                    train(TrainConfig(data=(str(tmp / "data"),), output=str(out), obs_size=name, updates=args.updates,
                                      model=variant, freeze_perception=frozen, trunk=str(trunk) if frozen else "",
                                      checkpoint_every=10**9, threads=threads),
                          quiet=True)
                    rows = list(csv.DictReader(open(out / "metrics.csv")))
                    print(f"| {variant}{' (perception frozen)' if frozen else ''} | {name} | {threads or 'default'} | "
                          f"{float(rows[-1]['steps_per_s']):.0f} | {env_only(tmp / 'data', size):.0f} | "
                          f"{learner_only(size, variant, frozen):.0f} |")
        print("\n| ONNX policy, 640x360, one core | median ms | file MB | max logit diff vs torch |")
        print("|---|---|---|---|")
        for variant in models:
            for fp16 in (False, True):
                ms, mb, diff = onnx_latency((640, 360), variant, tmp, fp16)
                print(f"| model {variant}, {'fp16 weights' if fp16 else 'fp32'} | {ms:.2f} | {mb:.1f} | {diff:.1e} |")


if __name__ == "__main__":
    main()
