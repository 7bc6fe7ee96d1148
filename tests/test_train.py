"""`scope train` smoke runs through the real CLI on a tiny synthetic set, export parity, and
`scope detect` running the exported policy."""

import csv
import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

torch = pytest.importorskip("torch")
pytest.importorskip("gymnasium")

from scopecli.cli import main  # noqa: E402
from scopecli.data.ideal import tile_counts  # noqa: E402
from scopecli.data.synth import ProceduralScene, write_visdrone  # noqa: E402
from scopecli.policies import observation  # noqa: E402
from scopecli.training.policy_net import ScopeNet  # noqa: E402

pytestmark = pytest.mark.slow  # Ray, live streams and training runs: the full suite only

TINY = ["--obs-size", "96x54", "--num-envs", "2", "--num-steps", "4", "-q"]
# the thesis's model C, trained by A2C alone, zooms that never fail (the defaults train the shipped policy)
THESIS = ["--model", "C", "--perception-steps", "0", "--imitation-updates", "0", "--no-freeze-perception",
          "--zoom-recall", "ideal"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("train-data")
    write_visdrone(root, "a", ProceduralScene(384, 216, 16, seed=1, size_range=(14, 24), roads=True, frames_hint=12), 12,
                   video=False)
    return root


@pytest.fixture(scope="module")
def run(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    result = CliRunner().invoke(main, ["train", *THESIS, "--data", str(data), "--output", str(out), "--updates", "24",
                                       "--checkpoint-every", "12", *TINY])
    assert result.exit_code == 0, result.output
    return out, json.loads(result.stdout.strip().splitlines()[-1])


def test_smoke_run_writes_checkpoints_metrics_and_plot(run):
    out, record = run
    assert record["checkpoint"].endswith("update-0000024.pt")
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["update-0000012.pt", "update-0000024.pt"]
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    assert len(rows) == 24 and int(rows[-1]["env_steps"]) == 24 * 2 * 4
    for key in ("policy_loss", "value_loss", "entropy", "aux_loss"):
        assert all(math.isfinite(float(r[key])) for r in rows)
    probs = [float(rows[-1][f"p_a{k}"]) for k in range(7)]
    assert sum(probs) == pytest.approx(1.0, abs=1e-3)
    assert (out / "training.png").stat().st_size > 0


def test_resume_continues_from_the_checkpoint(run, data, tmp_path):
    out, record = run
    result = CliRunner().invoke(main, ["train", *THESIS, "--data", str(data), "--output", str(out), "--updates", "30",
                                       "--resume", record["checkpoint"], *TINY])
    assert result.exit_code == 0, result.output
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    assert [int(r["update"]) for r in rows[-6:]] == [25, 26, 27, 28, 29, 30]
    assert int(rows[-1]["env_steps"]) == 30 * 2 * 4


def test_export_parity_and_detect_runs_the_exported_policy(run, tmp_path):
    import cv2
    from conftest import constant_model, write_video

    _, record = run
    policy = tmp_path / "policy.onnx"
    result = CliRunner().invoke(main, ["export-onnx", record["checkpoint"], "-o", str(policy), "--fp16"])
    assert result.exit_code == 0, result.output
    parity = json.loads(result.stdout)
    assert parity["agree"] == parity["checked"] and parity["max_abs_diff"] < 1e-2
    resized = CliRunner().invoke(main, ["export-onnx", record["checkpoint"], "-o", str(tmp_path / "p2.onnx"),
                                        "--input-size", "320"])
    assert resized.exit_code == 2 and "--input-size is for detectors" in resized.output
    assert not (tmp_path / "p2.onnx").exists()
    # and by hand, apart from the exporter: torch on the checkpoint against onnxruntime on the file
    from pathlib import Path

    import onnxruntime as ort

    from scopecli.training.checkpoints import load_checkpoint
    from scopecli.training.export import build_model

    model = build_model(load_checkpoint(Path(record["checkpoint"]), "checkpoint"), Path(record["checkpoint"]))
    session = ort.InferenceSession(str(policy), providers=["CPUExecutionProvider"])
    views = np.random.default_rng(3).integers(0, 255, (2, 54, 96, 3), dtype=np.uint8)
    x = torch.from_numpy(views).permute(0, 3, 1, 2).float() / 255
    h, c = model.initial_state(2)
    with torch.no_grad():
        expected = model(x, h, c)[0].numpy()
    got = session.run(["logits"], {"observation": x.numpy(), "h0": h.numpy(), "c0": c.numpy()})[0]
    np.testing.assert_allclose(got, expected, atol=2e-2)  # fp16 weights
    assert (got.argmax(1) == expected.argmax(1)).all()
    out = np.zeros((1, 6, 84), np.float32)
    out[0, :, 40] = [32, 32, 12, 8, 0.9, 0.1]
    det = constant_model(tmp_path / "d.onnx", {"output0": out}, metadata={"names": "{0: 'car', 1: 'truck'}"})
    clip = write_video(tmp_path / "c.mp4", frames=6)
    ran = CliRunner().invoke(main, ["detect", str(clip), "-o", str(tmp_path / "o"), "--detector", str(det),
                                    "--policy", "scopenet", "--policy-model", str(policy), "-q", "--no-video"])
    assert ran.exit_code == 0, ran.output
    assert json.loads(ran.stdout)["frames"] == 6
    assert cv2 is not None


@pytest.mark.parametrize("variant,aux,hidden", [("A", 0, 512), ("B", 1, 512), ("C", 2, 512), ("D", 2, 256)])
def test_model_variants_have_the_interface_shapes(variant, aux, hidden):
    model = ScopeNet(7, (96, 54), variant)
    h, c = model.initial_state(3)
    logits, value, h1, c1, counts = model(torch.rand(3, 3, 54, 96), h, c)
    assert logits.shape == (3, 7) and value.shape == (3, 1) and h1.shape == (1, 3, hidden) and counts.shape == (3, aux)


def test_nan_guard_stops_with_a_message_and_saves_nothing_broken(data, tmp_path):
    result = CliRunner().invoke(main, ["train", *THESIS, "--data", str(data), "--output", str(tmp_path), "--updates", "40",
                                       "--lr", "1e30", "--checkpoint-every", "1000", *TINY])
    assert result.exit_code == 2 and "training diverged at update" in result.stderr
    assert list((tmp_path / "checkpoints").iterdir()) == []


def test_oracle_imitation_warm_start_runs_then_hands_over_to_a2c(data, tmp_path):
    result = CliRunner().invoke(main, ["train", *THESIS, "--data", str(data), "--output", str(tmp_path), "--updates", "10",
                                       "--imitation-updates", "6", "--checkpoint-every", "1000", *TINY])
    assert result.exit_code == 0, result.output
    rows = list(csv.DictReader(open(tmp_path / "metrics.csv")))
    assert len(rows) == 10 and all(math.isfinite(float(r["policy_loss"])) for r in rows)
    # cross-entropy on the oracle's action is positive; the A2C loss after it need not be
    assert all(float(r["policy_loss"]) > 0 for r in rows[:6])


@pytest.mark.parametrize("variant", ["C", "D"])
def test_perception_warm_start_teaches_the_tile_head_where_unmarked_objects_are(data, tmp_path, variant):
    from scopecli.training import train_policy as trainer
    from scopecli.training.hyperparameters import TrainConfig

    cfg = TrainConfig(data=(str(data),), output=str(tmp_path), obs_size="96x54", num_envs=4, num_steps=4,
                      perception_steps=60, perception_lr=1e-3)
    stages = trainer._stages(cfg)
    model = ScopeNet(7, (96, 54), variant)

    def tile_loss(seed: int) -> float:  # the same random batch of marked frames each time
        rng = np.random.default_rng(seed)
        losses = []
        for _ in range(4):
            stage = stages[rng.integers(len(stages))]
            t = int(rng.integers(len(stage.truth)))
            truth = stage.truth[t]
            held = rng.random(len(truth.ids)) < 0.5
            obs = observation.draw_marks(np.array(stage.frames[t]), truth.xyxy[held], stage.letterbox)
            target = torch.from_numpy(tile_counts(truth.xyxy[~held], stage.grid.tiles, 0.5) > 0).float()[None]
            with torch.no_grad():
                logits = model.perceive(trainer._tensor(obs[None]))[1]
            losses.append(torch.nn.functional.binary_cross_entropy_with_logits(logits, target).item())
        return float(np.mean(losses))

    before = tile_loss(7)
    seconds = trainer.perception_warm_start(model, stages, cfg, np.random.default_rng(0), quiet=True)
    assert seconds > 0 and tile_loss(7) < 0.8 * before


@pytest.mark.parametrize("content", [b"# not a checkpoint\n", b""])
def test_export_of_a_file_that_is_no_checkpoint_is_a_one_line_error(tmp_path, content):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(content)
    result = CliRunner().invoke(main, ["export-onnx", str(bad), "-o", str(tmp_path / "x.onnx")])
    assert result.exit_code == 2 and "not a scope train checkpoint" in result.stderr
    assert not (tmp_path / "x.onnx").exists()


def test_model_d_pools_each_tile_over_the_cells_under_it():
    from scopecli.core.grid import TileGrid

    model = ScopeNet(7, (640, 360), "D")
    tiles = TileGrid(640, 360, 2, 3).tiles
    assert len(model.regions) == len(tiles)
    covered = np.zeros((45, 80), bool)
    for (y0, y1, x0, x1), (tx0, ty0, tx1, ty1) in zip(model.regions, tiles):
        assert abs(x0 * 8 - tx0) <= 8 and abs(x1 * 8 - tx1) <= 8 and abs(y0 * 8 - ty0) <= 8 and abs(y1 * 8 - ty1) <= 8
        covered[y0:y1, x0:x1] = True
    assert covered.all()


def test_model_d_keeps_the_detector_trunk_it_starts_from(data, tmp_path):
    from conftest import constant_model, write_video

    runner = CliRunner()
    det = runner.invoke(main, ["train", "--target", "detector", "--data", str(data), "--output", str(tmp_path / "det"),
                               "--epochs", "1", "--steps-per-epoch", "2", "--batch", "2", "--view", "64", "-q"])
    assert det.exit_code == 0, det.output
    trunk = json.loads(det.stdout.strip().splitlines()[-1])["checkpoint"]
    result = runner.invoke(main, ["train", *THESIS, "--data", str(data), "--output", str(tmp_path / "d"), "--model", "D",
                                  "--trunk", trunk, "--perception-steps", "3", "--perception-batch", "2",
                                  "--freeze-perception", "--imitation-updates", "3", "--updates", "6",
                                  "--checkpoint-every", "3", *TINY])
    assert result.exit_code == 0, result.output
    ckpt = json.loads(result.stdout.strip().splitlines()[-1])["checkpoint"]
    detector, policy = torch.load(trunk, weights_only=True)["model"], torch.load(ckpt, weights_only=True)["model"]
    for name, weight in detector.items():  # weights and batch-norm statistics alike
        assert torch.equal(policy[f"trunk.{name}"], weight), name
    # --freeze-perception: A2C (updates 4-6) moved the recurrent core, not the cell head
    earlier = torch.load(tmp_path / "d" / "checkpoints" / "update-0000003.pt", weights_only=True)["model"]
    assert all(torch.equal(earlier[k], v) for k, v in policy.items() if k.startswith("cells."))
    assert not torch.equal(earlier["lstm.weight_hh_l0"], policy["lstm.weight_hh_l0"])
    onnx_path = tmp_path / "d.onnx"
    exported = runner.invoke(main, ["export-onnx", ckpt, "-o", str(onnx_path)])
    assert exported.exit_code == 0, exported.output
    assert json.loads(exported.stdout)["agree"] == json.loads(exported.stdout)["checked"]
    out = np.zeros((1, 6, 84), np.float32)
    clip = write_video(tmp_path / "c.mp4", frames=4)
    ran = runner.invoke(main, ["detect", str(clip), "-o", str(tmp_path / "o"), "--no-video", "-q", "--detector",
                               str(constant_model(tmp_path / "m.onnx", {"output0": out})), "--policy", "scopenet",
                               "--policy-model", str(onnx_path)])
    assert ran.exit_code == 0, ran.output


def test_trunk_is_refused_for_models_without_one(data, tmp_path):
    (tmp_path / "x.pt").write_bytes(b"not read: the model check comes first")
    result = CliRunner().invoke(main, ["train", *THESIS, "--data", str(data), "--output", str(tmp_path), "--trunk",
                                       str(tmp_path / "x.pt"), "--updates", "2", *TINY])
    assert result.exit_code == 2 and "x.pt: only model D has a detector trunk" in result.stderr


def test_zoom_recall_is_the_detectors_own_on_the_training_frames(data, tmp_path):
    from conftest import constant_model

    result = CliRunner().invoke(main, ["train", *THESIS, "--zoom-recall", str(tmp_path / "gone.onnx"), "--data", str(data),
                                       "--output", str(tmp_path / "r"), "--updates", "2", *TINY])
    assert result.exit_code == 2 and "no such detector model" in result.stderr and result.stderr.count("\n") == 1
    blind = constant_model(tmp_path / "blind.onnx", {"output0": np.zeros((1, 6, 84), np.float32)})  # finds nothing
    result = CliRunner().invoke(main, ["train", *THESIS, "--zoom-recall", str(blind), "--data", str(data),
                                       "--output", str(tmp_path / "b"), "--updates", "2", *TINY])
    assert result.exit_code == 0, result.output
    measured = json.loads((tmp_path / "b" / "zoom_recall.json").read_text())
    assert measured["recall"] and set(measured["recall"]) == {0.0} and measured["input_px"] == 64


def test_mark_cells_see_the_marks_the_observation_draws_and_nothing_else():
    from scopecli.data.synth import ProceduralScene
    from scopecli.training.policy_net import mark_cells

    frame = next(ProceduralScene(1920, 1080, 60, seed=5, roads=True, frames_hint=1).frames(1)).image
    obs, box = observation.downsample(frame, (640, 360))
    plain = mark_cells(torch.from_numpy(obs).permute(2, 0, 1)[None].float() / 255)
    assert plain.shape == (1, 3, 45, 80) and plain.sum() == 0  # vehicles of every colour, no mark
    tracked = np.array([[300, 300, 340, 330], [1500, 900, 1560, 960]], np.float32)
    marked = observation.draw_marks(obs.copy(), tracked, box)
    here = mark_cells(torch.from_numpy(marked).permute(2, 0, 1)[None].float() / 255)[0, 0].numpy()
    centres = box.points((tracked[:, :2] + tracked[:, 2:]) / 2) // 8
    assert {tuple(c) for c in np.argwhere(here > 0.5)[:, ::-1]} >= {tuple(c) for c in centres.astype(int)}
    assert (here > 0.5).sum() <= 8  # a 4x4 px mark touches at most 4 cells


class _Payload:
    """Unpickling this creates a file: proof that a checkpoint's code ran."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.mark.parametrize("command", [
    ["export-onnx", "{ckpt}", "-o", "{tmp}/out.onnx"],
    ["train", *THESIS, "--data", "{data}", "--output", "{tmp}/r1", "--updates", "2", "--resume", "{ckpt}", *TINY],
    ["train", *THESIS, "--data", "{data}", "--output", "{tmp}/r2", "--updates", "2", "--model", "D", "--trunk", "{ckpt}",
     *TINY],
    ["train", "--target", "detector", "--data", "{data}", "--output", "{tmp}/r3", "--epochs", "1", "--resume", "{ckpt}", "-q"],
])
def test_a_crafted_checkpoint_is_refused_and_never_runs(command, data, tmp_path):
    marker = tmp_path / "pwned"
    ckpt = tmp_path / "evil.pt"
    torch.save({"kind": "detector", "model": _Payload(marker)}, ckpt)
    torch.load(ckpt, weights_only=False)  # the payload is live: an unsafe load runs it ...
    assert marker.exists()
    marker.unlink()
    args = [a.format(ckpt=ckpt, data=data, tmp=tmp_path) for a in command]
    result = CliRunner().invoke(main, args)
    assert not marker.exists()  # ... scope's load does not
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert result.stderr.count("\n") == 1 and "evil.pt: not a scope train checkpoint" in result.stderr


def test_a_foreign_file_as_checkpoint_is_one_line(tmp_path):
    junk = tmp_path / "notes.pt"
    junk.write_text("hello")
    result = CliRunner().invoke(main, ["export-onnx", str(junk), "-o", str(tmp_path / "m.onnx")])
    assert result.exit_code == 2 and result.stderr.count("\n") == 1 and "notes.pt: not a scope train checkpoint" in result.stderr


def test_val_scores_every_checkpoint_and_keeps_the_best(data, tmp_path):
    result = CliRunner().invoke(main, ["train", *THESIS, "--data", str(data), "--val", str(data), "--output", str(tmp_path),
                                       "--updates", "4", "--checkpoint-every", "2", *TINY])
    assert result.exit_code == 0, result.output
    rows = [line.split(",") for line in (tmp_path / "validation.csv").read_text().splitlines()]
    assert [int(u) for u, _ in rows] == [2, 4] and all(-1 <= float(g) <= 1 for _, g in rows)
    best = torch.load(tmp_path / "checkpoints" / "best.pt", weights_only=True)
    first = max(rows, key=lambda r: float(r[1]))  # the earliest of the best
    assert best["update"] == int(first[0]) and best["validation"]["val_gain"] == pytest.approx(float(first[1]), abs=1e-4)


def test_the_defaults_train_the_shipped_policy_from_the_shipped_detector(data, tmp_path):
    """`scope train --data DIR` alone: model D at 640x360, the shipped detector's weights as its
    trunk and the shipped detector's recall for failing zooms (budgets cut for the test)."""
    from scopecli.core.shipped import shipped_model
    from scopecli.training.checkpoints import load_checkpoint

    result = CliRunner().invoke(main, ["train", "--data", str(data), "--output", str(tmp_path), "--updates", "2",
                                       "--imitation-updates", "1", "--perception-steps", "2", "--perception-batch", "2",
                                       "--num-envs", "2", "--num-steps", "2", "-q"])
    assert result.exit_code == 0, result.output
    ckpt = load_checkpoint(json.loads(result.stdout.strip().splitlines()[-1])["checkpoint"], "checkpoint")
    assert ckpt["variant"] == "D" and tuple(ckpt["obs_size"]) == (640, 360) and ckpt["actions"] == 7
    assert ckpt["config"]["zoom_recall"] == "shipped" and ckpt["config"]["freeze_perception"]
    trunk = load_checkpoint(shipped_model("vehicle-net.pt"), "--trunk", ("detector",))["model"]
    assert all(torch.equal(ckpt["model"][f"trunk.{k}"], v) for k, v in trunk.items())
