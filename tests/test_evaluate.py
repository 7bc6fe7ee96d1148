"""Scores on hand-made cases with known answers, and `scope synth` / `scope eval` end to end."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from scopecli.cli import main
from scopecli.core.detections import Detections
from scopecli.core.truth import FrameTruth
from scopecli.data.datasets import open_dataset
from scopecli.data.synth import ProceduralScene, write_visdrone
from scopecli.evaluate.metrics import coco_ap, hota, mot_metrics
from scopecli.evaluate.runs import ideal_recall, make_eval_policy
from scopecli.pipeline import GridSpec
from scopecli.policies.base import SKIP, Policy

TWO = np.array([[0, 0, 10, 10], [20, 20, 30, 30]], np.float32)


def truth(xyxy=TWO, ids=(1, 2), ignore=None):
    return FrameTruth(xyxy, np.array(ids), np.array(["car"] * len(xyxy), dtype=object),
                      np.zeros((0, 4), np.float32) if ignore is None else np.array(ignore, np.float32))


def dets(xyxy, scores, ids=None):
    return Detections(np.array(xyxy, np.float32).reshape(-1, 4), scores, np.zeros(len(scores)),
                      np.arange(1, len(scores) + 1) if ids is None else ids)


def test_ap_perfect_one_missed_and_false_positive():
    assert coco_ap([truth()], [dets(TWO, [0.9, 0.8])])["AP50"] == pytest.approx(1.0)
    assert coco_ap([truth()], [dets(TWO[:1], [0.9])])["AP50"] == pytest.approx(51 / 101)  # recall stops at 0.5
    # a false positive scored above both hits: precision 1/2 at recall 0.5, 2/3 at recall 1
    fp = coco_ap([truth()], [dets([[50, 50, 60, 60], *TWO], [0.95, 0.9, 0.8])])
    assert fp["AP50"] == pytest.approx(2 / 3, abs=0.01)


def test_detections_in_ignore_regions_are_not_false_positives():
    t = truth(ignore=[[40, 40, 80, 80]])
    assert coco_ap([t], [dets([[50, 50, 60, 60], *TWO], [0.95, 0.9, 0.8])])["AP50"] == pytest.approx(1.0)


def test_ap_counts_up_to_500_detections_per_frame():
    xs = np.arange(300, dtype=np.float32) * 12
    many = np.stack([xs, xs * 0, xs + 10, xs * 0 + 10], 1)
    t = FrameTruth(many, np.arange(300), np.array(["car"] * 300, dtype=object))
    assert coco_ap([t], [dets(many, np.linspace(0.9, 0.5, 300))])["AP50"] == pytest.approx(1.0)


def test_mot_metrics_see_an_id_switch():
    frames = [truth(), truth()]
    perfect = mot_metrics([frames], [[dets(TWO, [1, 1], [1, 2]), dets(TWO, [1, 1], [1, 2])]])
    assert perfect == {"MOTA": 1.0, "IDF1": 1.0, "HOTA": 1.0, "DetA": 1.0, "AssA": 1.0}
    swapped = mot_metrics([frames], [[dets(TWO, [1, 1], [1, 2]), dets(TWO, [1, 1], [2, 1])]])
    assert swapped["MOTA"] == pytest.approx(0.5) and swapped["IDF1"] < 1.0
    # every id pair agrees on one frame of two: each match scores 1 / (2 + 2 - 1), detection is perfect
    assert swapped["DetA"] == 1.0 and swapped["AssA"] == pytest.approx(1 / 3)
    assert swapped["HOTA"] == pytest.approx(np.sqrt(1 / 3))


def test_hota_separates_detection_association_and_localisation():
    missed = hota([[truth()]], [[dets(TWO[:1], [1], [7])]])  # one of two found, its track whole
    assert missed == pytest.approx({"HOTA": np.sqrt(0.5), "DetA": 0.5, "AssA": 1.0})
    loose = hota([[truth(TWO[:1], (1,))]], [[dets([[0, 0, 10, 5.2]], [1], [3])]])  # IoU 0.52
    assert loose == pytest.approx({"HOTA": 10 / 19, "DetA": 10 / 19, "AssA": 10 / 19})  # a hit at alpha 0.05 ... 0.5
    # a track that follows object 1 for 3 frames, then jumps to object 2 for 1: the whole track
    # aligns best with object 1, so frame 4 counts as a match of a track to the wrong object
    seq = [truth(), truth(), truth(), truth()]
    follow = [dets(TWO[:1], [1], [5])] * 3 + [dets(TWO[1:], [1], [5])]
    result = hota([seq], [follow])
    assert result["DetA"] == pytest.approx(4 / 8)  # 4 hits, 4 objects missed, no false track
    # matches: (1, 5) three times, (2, 5) once; |1| = 4, |2| = 4, |5| = 4 frames
    assert result["AssA"] == pytest.approx((3 * 3 / (4 + 4 - 3) + 1 * 1 / (4 + 4 - 1)) / 4)
    ignored = hota([[truth(ignore=[[40, 40, 80, 80]])]], [[dets([*TWO, [50, 50, 60, 60]], [1, 1, 1], [1, 2, 3])]])
    assert ignored["HOTA"] == 1.0  # the track inside the ignore region counts neither way


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    scene = ProceduralScene(480, 270, n_objects=20, seed=3, size_range=(16, 30), roads=True, frames_hint=24, speed=2)
    write_visdrone(root, "tiny", scene, 24, video=False)
    return root


class Never(Policy):
    name = "never"

    def plan(self, frame_index, observation):
        return SKIP


def test_ideal_recall_orders_policies_sensibly(tiny):
    (seq,) = open_dataset(tiny)
    grid = GridSpec(2, 3).build(480, 270, "tiny")
    every = ideal_recall(seq, lambda world: make_eval_policy("tiles", world, 0.25), grid)
    never = ideal_recall(seq, lambda tracked: Never(), grid)
    oracle = ideal_recall(seq, lambda world: make_eval_policy("oracle", world, 0.25), grid)
    rr = ideal_recall(seq, lambda world: make_eval_policy("round-robin:4", world, 0.25), grid)
    assert every.recall[0.5] == pytest.approx(1.0) and every.keyframe_ratio == 1.0
    assert never.recall[0.5] == 0.0 and never.keyframe_ratio == 0.0
    assert oracle.recall[1.0] >= rr.recall[1.0]
    assert every.recall[1.0] <= every.recall[0.5]  # stricter containment never tracks more


def test_scope_synth_writes_a_visdrone_sequence(tmp_path):
    result = CliRunner().invoke(main, ["synth", str(tmp_path), "--frames", "5", "--size", "320x180", "--seed", "1"])
    assert result.exit_code == 0, result.output
    record = json.loads(result.stdout)
    assert record["frames"] == 5
    assert len(list((tmp_path / "sequences" / "procedural-1").glob("*.jpg"))) == 5
    assert (tmp_path / "procedural-1.mp4").exists() and (tmp_path / "annotations" / "procedural-1.txt").exists()
    (tmp_path / "x.txt").write_text("0 0.5 0.5 0.1 0.1\n")
    bad = CliRunner().invoke(main, ["synth", str(tmp_path), "--labels", str(tmp_path / "x.txt")])
    assert bad.exit_code == 2 and "--labels needs --background" in bad.stderr



def test_scope_synth_every_nth_frame_is_the_same_scene_sampled_and_pan_moves_the_camera(tmp_path):
    """`--every 5 --frames 3` keeps frames 0, 5 and 10 of the scene `--frames 11` renders, boxes
    and pixels; `--pan 6 0` moves the camera 6 px a frame further right than `--pan 0 0`."""
    import cv2

    from scopecli.data.datasets import open_dataset

    scene = ["--size", "480x270", "--seed", "2", "--altitude-change", "0", "--roll", "0", "--no-video"]
    for out, frames, every, pan in (("dense", "11", "1", "0"), ("sparse", "3", "5", "0"), ("panned", "11", "1", "6")):
        result = CliRunner().invoke(main, ["synth", str(tmp_path / out), "--frames", frames, "--every", every,
                                           "--pan", pan, "0", *scene])
        assert result.exit_code == 0, result.output
    dense, sparse, panned = (open_dataset(tmp_path / out)[0] for out in ("dense", "sparse", "panned"))
    assert len(sparse.truth) == 3
    for k, truth in enumerate(sparse.truth):
        np.testing.assert_array_equal(truth.xyxy, dense.truth[5 * k].xyxy)
        assert sparse.frames.files[k].read_bytes() == dense.frames.files[5 * k].read_bytes()

    def ground_shift(seq) -> np.ndarray:  # how far the ground moved from frame 0 to frame 10
        a, b = (cv2.imread(str(seq.frames.files[i]), cv2.IMREAD_GRAYSCALE).astype(np.float32) for i in (0, 10))
        return np.array(cv2.phaseCorrelate(a, b)[0])

    np.testing.assert_allclose(ground_shift(panned) - ground_shift(dense), [-60, 0], atol=3)
    bad = CliRunner().invoke(main, ["synth", str(tmp_path / "x"), "--every", "0"])
    assert bad.exit_code == 2 and "--every" in bad.stderr


def test_scope_synth_flies_over_an_unlabelled_photo(tmp_path):
    """Without --labels a photo still gives a clip (to watch), its annotations empty, and says so."""
    import cv2

    rng = np.random.default_rng(0)
    photo = tmp_path / "site.jpg"
    cv2.imwrite(str(photo), cv2.GaussianBlur(rng.integers(0, 255, (360, 640, 3), np.uint8), (0, 0), 3))
    result = CliRunner().invoke(main, ["synth", str(tmp_path / "out"), "--background", str(photo), "--frames", "6",
                                       "--size", "320x180"])
    assert result.exit_code == 0, result.output
    assert "no --labels" in result.stderr and "site.jpg" in result.stderr
    out = tmp_path / "out"
    assert (out / "annotations" / "flyover-site-0.txt").read_text() == ""
    frames = sorted((out / "sequences" / "flyover-site-0").glob("*.jpg"))
    assert len(frames) == 6 and cv2.imread(str(frames[0])).std() > 5  # the photo, not a blank frame
    assert (out / "flyover-site-0.mp4").stat().st_size > 0


@pytest.mark.slow
def test_scope_eval_end_to_end_with_the_ideal_detector(tiny, tmp_path):
    out = tmp_path / "results"
    result = CliRunner().invoke(main, ["eval", "--data", str(tiny), "--detector", "ideal", "-o", str(out), "-q",
                                       "--policy", "tiles", "--policy", "interval:2", "--policy", "round-robin:4",
                                       "--policy", "oracle", "--grid", "2x3"])
    assert result.exit_code == 0, result.output
    assert "| tiles |" in result.stdout and "| oracle |" in result.stdout and "recall @1.0" in result.stdout
    report = json.loads((out / "eval.json").read_text())
    rows = {r["policy"]: r for r in report["pipeline"]}
    assert rows["tiles"]["AP50"] > 0.9 and rows["tiles"]["detector_calls_per_frame"] == 6
    assert rows["round-robin:4"]["keyframe_ratio"] == pytest.approx(0.25)
    # the schedules given, then round-robin and random at the matched ratio (no learned policy: 25%), the oracle
    assert [r["policy"] for r in report["ideal_recall"]] == ["interval:2", "round-robin:4", "random:0.25", "oracle"]
    assert {r["policy"]: r for r in report["ideal_recall"]}["interval:2"]["keyframe_ratio"] == pytest.approx(0.5, abs=0.1)
    for name in ("pipeline.csv", "ideal_recall.csv", "ideal_recall.png", "pr_tiles.png", "pr_oracle.png"):
        assert (out / name).stat().st_size > 0


def test_several_sequences_are_scored_one_by_one_too_and_each_policys_weakest_named(tmp_path):
    for name, seed, speed in (("calm", 1, 1), ("busy", 2, 8)):
        scene = ProceduralScene(480, 270, n_objects=20, seed=seed, size_range=(16, 30), roads=True, frames_hint=24,
                                speed=speed)
        write_visdrone(tmp_path / name, name, scene, 24, video=False)
    args = ["eval", "--detector", "ideal", "--policy", "round-robin:4", "--policy", "tiles", "--grid", "2x3",
            "--no-ideal-recall", "-q"]

    def evaluate(*names):
        out = tmp_path / "-".join(names)
        data = [a for n in names for a in ("--data", str(tmp_path / n))]
        result = CliRunner().invoke(main, [*args, *data, "-o", str(out)])
        assert result.exit_code == 0, result.output
        return result, json.loads((out / "eval.json").read_text()), out

    both, report, out = evaluate("calm", "busy")
    per = {r["sequence"]: r for r in report["per_sequence"]}
    assert list(per) == ["calm", "busy", "weakest"] and (out / "per_sequence.csv").stat().st_size > 0
    assert "| weakest |" in both.stdout
    for name in ("calm", "busy"):
        alone, alone_report, _ = evaluate(name)  # the sequence's row is what it scores alone
        assert "per_sequence" not in alone_report and "Per sequence" not in alone.stdout
        for row in alone_report["pipeline"]:
            assert per[name][row["policy"]]["AP50"] == pytest.approx(row["AP50"])
            assert per[name][row["policy"]]["calls"] == pytest.approx(row["detector_calls_per_frame"], abs=0.005)
    for policy in ("round-robin:4", "tiles"):
        worst = min(("calm", "busy"), key=lambda n: per[n][policy]["AP50"])
        assert per["weakest"][policy] == {**per[worst][policy], "of": worst}
    assert per["calm"]["round-robin:4"]["AP50"] != per["busy"]["round-robin:4"]["AP50"]
    # result files too: the labels themselves, half of busy's frames left out
    files = tmp_path / "files"
    files.mkdir()
    for name in ("calm", "busy"):
        rows = (tmp_path / name / "annotations" / f"{name}.txt").read_text().splitlines()
        kept = [r for r in rows if name == "calm" or int(r.split(",")[0]) <= 12]
        (files / f"{name}.txt").write_text("\n".join(kept) + "\n")
    scored = CliRunner().invoke(main, ["eval", "--data", str(tmp_path / "calm"), "--data", str(tmp_path / "busy"),
                                       "--results", str(files), "-q"])
    assert scored.exit_code == 0, scored.output
    assert "| calm | 24 | 1.000 |" in scored.stdout and "| weakest |  | 0." in scored.stdout
    assert scored.stdout.rstrip().endswith(" busy |")


def test_scope_eval_with_an_onnx_detector_and_bad_inputs(tiny, tmp_path):
    from conftest import constant_model

    out = np.zeros((1, 6, 84), np.float32)
    out[0, :, 40] = [32, 32, 12, 8, 0.9, 0.1]
    model = constant_model(tmp_path / "d.onnx", {"output0": out}, metadata={"names": "{0: 'car', 1: 'truck'}"})
    ok = CliRunner().invoke(main, ["eval", "--data", str(tiny), "--detector", str(model), "--policy", "round-robin",
                                   "--no-ideal-recall", "-q"])
    assert ok.exit_code == 0, ok.output
    assert "| round-robin |" in ok.stdout
    header, _, row = [line.split(" | ") for line in ok.stdout.splitlines() if line.startswith("|")][:3]
    per_class = row[header.index("AP@0.5 per class")]
    assert per_class.startswith("car 0.") and "truck" not in per_class  # the scene has no truck the model could name
    missing = CliRunner().invoke(main, ["eval", "--data", str(tmp_path / "nothing"), "--detector", "ideal"])
    assert missing.exit_code == 2 and "no such folder" in missing.stderr
    unknown = CliRunner().invoke(main, ["eval", "--data", str(tiny), "--detector", "ideal", "--categories", "boat"])
    assert unknown.exit_code == 2 and "none of the categories boat occur" in unknown.stderr


def test_eval_reads_repeatable_options_from_yaml(tiny, tmp_path):
    cfg = tmp_path / "eval.yaml"
    cfg.write_text(f"data: [{tiny}]\ndetector: ideal\npolicy: [tiles, oracle]\nideal-recall: false\n")
    result = CliRunner().invoke(main, ["eval", "--config", str(cfg), "-q"])
    assert result.exit_code == 0, result.output
    assert "| tiles |" in result.stdout and "| oracle |" in result.stdout and "| full-frame |" not in result.stdout


def test_ideal_recall_feeds_a_learned_policy_observations_with_marks(tmp_path):
    import cv2
    from conftest import scopenet_model

    from scopecli.policies.scopenet import ScopeNetPolicy

    seq_dir = tmp_path / "sequences" / "grey"  # lossless neutral grey: only marks move blue - green
    seq_dir.mkdir(parents=True)
    for i in range(10):
        cv2.imwrite(str(seq_dir / f"{i + 1:07d}.png"), np.full((270, 480, 3), 128, np.uint8))
    (tmp_path / "annotations").mkdir()
    lines = [f"{f},{k},{x},40,20,10,1,4,0,0" for f in range(1, 11) for k, x in ((1, 340), (2, 400))]
    (tmp_path / "annotations" / "grey.txt").write_text("\n".join(lines) + "\n")
    (seq,) = open_dataset(tmp_path)
    bias = np.zeros(7, np.float32)
    bias[3] = 3  # zoom into tile 2 (top right, where both cars are) ...
    gain = np.zeros((7, 3), np.float32)
    gain[0, :2] = [2e5, -2e5]  # ... until their marks show: then skip
    model = scopenet_model(tmp_path / "p.onnx", bias, gain, obs=(160, 90))
    grid = GridSpec(2, 3).build(480, 270, "grey")
    result = ideal_recall(seq, lambda tracked: ScopeNetPolicy(model), grid, obs_size=(160, 90), thresholds=(0.5,))
    assert result.keyframe_ratio == pytest.approx(0.1)  # one zoom, then the marks make it skip
    assert result.recall[0.5] == pytest.approx(1.0)


def test_eval_json_stays_valid_json_when_a_metric_is_undefined(tiny, tmp_path):
    import shutil

    root = tmp_path / "empty"
    shutil.copytree(tiny, root)
    (root / "annotations" / "tiny.txt").write_text("")  # no objects: MOTA is -inf, AP undefined
    out = tmp_path / "results"
    result = CliRunner().invoke(main, ["eval", "--data", str(root), "--detector", "ideal", "--policy", "round-robin:4",
                                       "-o", str(out), "-q"])
    assert result.exit_code == 0, result.output

    def refuse(constant):
        raise AssertionError(f"{constant} is not JSON")

    report = json.loads((out / "eval.json").read_text(), parse_constant=refuse)
    assert report["pipeline"][0]["policy"] == "round-robin:4"


def test_best_f1_threshold_counts_each_truth_once_and_skips_ignore_regions():
    from scopecli.evaluate.metrics import best_f1_threshold

    truth = FrameTruth(np.array([[0, 0, 10, 10], [50, 50, 60, 60]], np.float32), np.array([1, 2]),
                       np.array(["car", "car"], dtype=object), np.array([[100, 100, 140, 140]], np.float32))
    found = Detections(np.array([[0, 0, 10, 10], [1, 0, 10, 10], [50, 50, 60, 61], [20, 20, 30, 30], [105, 105, 120, 120]],
                                np.float32), np.array([0.9, 0.8, 0.3, 0.2, 0.95]), np.zeros(5))
    # >= 0.25: 2 hits, 1 false (the duplicate; the box in the ignore region is neither): F1 0.8
    # >= 0.5: 1 hit, 1 false: 0.5; >= 0.85: 1 hit: 0.667; >= 0.1: the stray too: 0.667
    conf, f1 = best_f1_threshold([truth], [found], np.array([0.1, 0.25, 0.5, 0.85]))
    assert conf == 0.25 and f1 == pytest.approx(0.8)


def test_per_class_ap_scores_each_category_the_detector_names_and_only_those():
    from scopecli.core.truth import FrameTruth
    from scopecli.evaluate.metrics import per_class_ap50

    truth = [FrameTruth([[0, 0, 10, 10], [20, 0, 30, 10], [40, 0, 60, 10], [70, 0, 80, 10]], [1, 2, 3, 4],
                        ["car", "Car", "truck", "tree"])]
    names = ["car", "van", "truck"]
    # both cars found as cars; the truck found, but called a car; a stray van where nothing is
    found = [Detections([[0, 0, 10, 10], [20, 0, 30, 10], [40, 0, 60, 10], [90, 0, 99, 10]], [0.9, 0.8, 0.7, 0.6],
                        [0, 0, 0, 1])]
    assert per_class_ap50(truth, found, names) == {"car": pytest.approx(1.0), "truck": 0.0}  # no van, no tree in the truth
    assert coco_ap(truth, found)["AP50"] == pytest.approx(0.75, abs=0.01)  # class-agnostic: 3 of the 4 objects found
    assert per_class_ap50(truth, found, ["person"]) == {}


@pytest.mark.slow
def test_scoring_the_files_scope_detect_wrote_gives_what_scope_eval_measures(tmp_path):
    data = tmp_path / "data"
    write_visdrone(data, "clip", ProceduralScene(960, 540, 20, seed=6, size_range=(24, 44), roads=True,
                                                 frames_hint=16), 16, video=False)
    out = tmp_path / "out"
    common = ["--policy", "round-robin:2", "-q"]
    wrote = CliRunner().invoke(main, ["detect", str(data / "sequences" / "clip"), "-o", str(out), "--no-video", *common])
    assert wrote.exit_code == 0, wrote.output
    ran = CliRunner().invoke(main, ["eval", "--data", str(data), "--no-ideal-recall", "-o", str(tmp_path / "ran"), *common])
    scored = CliRunner().invoke(main, ["eval", "--data", str(data), "--results", str(out), "-o", str(tmp_path / "scored"),
                                       "-q"])
    assert ran.exit_code == 0 and scored.exit_code == 0, scored.output
    run = json.loads((tmp_path / "ran" / "eval.json").read_text())["pipeline"][0]
    files = json.loads((tmp_path / "scored" / "eval.json").read_text())["pipeline"][0]
    assert files["policy"] == "out" and "| out |" in scored.stdout and "Result files" in scored.stdout
    for key in ("AP50", "AP", "MOTA", "IDF1"):  # the files round boxes to 0.01 px and scores to 4 places
        assert files[key] == pytest.approx(run[key], abs=2e-3), key
    # the VisDrone file names VisDrone's categories (the shipped one-class detector writes car): it scores
    # per class wherever the run does, and where the run's `vehicle` names no dataset category too
    assert run["AP50_per_class"].keys() <= files["AP50_per_class"].keys() and run["AP50"] > 0.3
    (out / "clip.visdrone.txt").unlink()  # the MOT file: no classes, so no per-class figure
    (out / "clip.mot.txt").write_text("99,1,0,0,10,10,0.9,-1,-1,-1\n")
    late = CliRunner().invoke(main, ["eval", "--data", str(data), "--results", str(out), "-q"])
    assert late.exit_code == 1 and "clip.mot.txt:1: frame 99, but the sequence has 16 frames" in late.stderr
    both = CliRunner().invoke(main, ["eval", "--data", str(data), "--results", str(out), "--policy", "tiles"])
    assert both.exit_code == 2 and "give one" in both.stderr
