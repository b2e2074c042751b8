"""A tiny end-to-end run on generated data: train all stages (lab stages, real-context stage,
calibration) -> export ONNX -> matmap eval; and the warm-started recipe from exported files."""
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from matmap.export.data.fakes import write_kth_tips, write_minc2500, write_smdra, write_trashnet

pytest.importorskip("torch")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    from matmap.service.cli import app

    tmp = tmp_path_factory.mktemp("e2e")
    data = tmp / "data"
    write_smdra(data / "smdra", n_images=10)
    write_trashnet(data / "trashnet", per_class=4)    # 4: one calib photo per class (the lab expert's)
    write_minc2500(data / "minc2500")
    write_kth_tips(data / "kth_tips")
    out, onnx_dir = tmp / "run", tmp / "onnx"
    result = CliRunner().invoke(app, ["train", "all", "--data", str(data), "--out", str(out), "--export",
                                      str(onnx_dir), "--quick", "--threads", "1"])
    assert result.exit_code == 0, result.output + repr(result.exception)
    return app, data, out, onnx_dir


def test_every_stage_leaves_a_checkpoint_log_and_loss_png(run):
    _, _, out, onnx_dir = run
    for name in ("classifier.pt", "fcn32s.pt", "fcn16s.pt", "fcn8s.pt", "crf.pt", "final.ckpt",
                 "train_log.txt", "loss_curves.png", "history.json", "stage_times.json", "calibration.json",
                 "cls_real_probe/classifier.pt", "cls_real/classifier.pt", "cls_real_2/classifier.pt", "cls_real_3/classifier.pt", "fcn_real/fcn8s.pt",
                 "fcn_real_2/fcn8s.pt", "crf_real/crf.pt", "cls_real/loss_curves.png", "fcn_real_2/history.json",
                 "cls_expert/classifier.pt", "cls_expert_final/classifier.pt", "cls_expert_polish/classifier.pt"):
        assert (out / name).is_file(), name
    hist = json.loads((out / "history.json").read_text())
    assert {"classify", "fcn32s", "fcn16s", "fcn8s", "crf"} <= set(hist)
    assert all(len(v["loss"]) == 2 and np.isfinite(v["loss"]).all() for v in hist.values())
    for name in ("segmenter.onnx", "fcn.onnx", "classifier.onnx"):
        assert (onnx_dir / name).is_file()
        assert (out / "uncalibrated" / name).is_file()
    assert (out / "fcn8s_alone" / "fcn.onnx").is_file()


def test_rerun_resumes_and_skips_finished_stages(run):
    app, data, out, _ = run
    before = (out / "crf.pt").stat().st_mtime_ns
    result = CliRunner().invoke(app, ["train", "all", "--data", str(data), "--out", str(out), "--quick",
                                      "--threads", "1"])
    assert result.exit_code == 0, result.output
    assert (out / "crf.pt").stat().st_mtime_ns == before
    log = (out / "train_log.txt").read_text()
    assert "already trained" in log
    # the segmenter is unchanged, so its calibration fit is read back, not refitted
    assert "segmenter fit reused" in log
    first = json.loads((out / "calibration_segmenter.json").read_text())["fit"]
    assert json.loads((out / "calibration.json").read_text())["segmenter_temperature"] == first["t_seg"]


def test_eval_segmenter_json_and_confusion_png(run, tmp_path):
    app, data, _, onnx_dir = run
    for model, t in (("segmenter.onnx", "3"), ("fcn.onnx", "0")):  # the recipe's CRF runs T=3 (stride-4 grid)
        res = CliRunner().invoke(app, ["eval", "--model", str(onnx_dir / model), "--dataset", "smdra", "--root",
                                       str(data / "smdra"), "--size", "96", "--json", "--out", str(tmp_path / model)])
        assert res.exit_code == 0, res.output
        m = json.loads(res.output[res.output.index("{"):])
        assert m["crf_iterations"] == t and m["images"] == 2
        for key in ("pixel_acc", "mean_acc", "mean_iou", "fw_iou"):
            assert 0.0 <= m[key] <= 1.0
        assert "tile" in m["per_class"] and "plastic" in m["per_class"]
        assert (tmp_path / model / "confusion.png").stat().st_size > 1000


def test_eval_classifier_accuracy_and_patch_table(run):
    app, data, _, onnx_dir = run
    res = CliRunner().invoke(app, ["eval", "--model", str(onnx_dir / "classifier.onnx"), "--dataset", "trashnet",
                                   "--root", str(data / "trashnet"), "--size", "64", "--json"])
    assert res.exit_code == 0, res.output
    m = json.loads(res.output[res.output.index("{"):])
    assert m["samples"] == 20 and 0.0 <= m["accuracy"] <= 1.0
    assert set(m["per_class"]) == {"glass", "metal", "paper", "plastic"}   # cardboard counts as paper
    res = CliRunner().invoke(app, ["eval", "--model", str(onnx_dir / "classifier.onnx"), "--dataset", "smdra",
                                   "--root", str(data / "smdra"), "--size", "64", "--json"])
    assert res.exit_code == 0, res.output
    m = json.loads(res.output[res.output.index("{"):])
    assert set(m["accuracy_by_patch_size"]) == {"56"}          # 96 px photos: only 56 px patches fit


def test_eval_errors_are_clear(run, tmp_path):
    app, data, _, onnx_dir = run
    res = CliRunner().invoke(app, ["eval", "--model", str(tmp_path / "none.onnx"), "--dataset", "smdra", "--root",
                                   str(data / "smdra")])
    assert res.exit_code == 2 and "--model" in res.output
    res = CliRunner().invoke(app, ["eval", "--model", str(onnx_dir / "segmenter.onnx"), "--dataset", "trashnet",
                                   "--root", str(data / "trashnet")])
    assert res.exit_code == 2 and "smdra or minc" in res.output
    res = CliRunner().invoke(app, ["eval", "--model", str(onnx_dir / "segmenter.onnx"), "--dataset", "coco",
                                   "--root", str(data)])
    assert res.exit_code != 0


def test_recipe_crf_stage_keeps_the_fcn_trained_alone(run):
    """final.ckpt's segmenter = the last FCN phase's weights exactly (fcn_real_2/fcn8s.pt) + the
    stride-4 CRF (T=3) fitted on it, with the calibration fitted after."""
    import torch

    from matmap.export.models import load_checkpoint
    from matmap.export.train.segment import load_segmenter

    _, _, out, _ = run
    final = load_checkpoint(out / "final.ckpt").segmenter
    alone = load_segmenter(out / "fcn_real_2" / "fcn8s.pt")
    assert (final.crf.grid_stride, final.crf.window, final.crf_iterations) == (4, 3, 3)
    fcn = {k: v for k, v in alone.state_dict().items() if not k.startswith("crf.")}
    assert fcn and all(torch.equal(v, final.state_dict()[k]) for k, v in fcn.items())
    report = json.loads((out / "calibration.json").read_text())
    assert final.calibration.temperature == report["segmenter_temperature"]
    assert final.fcn_calibration["temperature"] == report["fcn_temperature"]
    assert list(final.calibration.known_classes) == report["known_classes"]
    assert 0 < report["measurement_confidence"] <= 1


def test_train_crf_rejects_an_unknown_mode(run):
    app, data, out, _ = run
    res = CliRunner().invoke(app, ["train", "crf", "--data", str(data), "--out", str(out), "--mode", "both"])
    assert res.exit_code == 2 and "frozen or joint" in res.output


def test_recipe_ships_the_fine_tuned_real_context_classifier(run):
    """final.ckpt's classifier = the last fine-tuning phase's classifier.pt, which differs from the
    linear probe before it in the backbone too; the probe changed only the linear layer."""
    import torch

    from matmap.export.models import load_checkpoint
    from matmap.export.train.classify import load_classifier
    from matmap.export.train.real import default_cls_phases

    _, _, out, _ = run
    final = load_checkpoint(out / "final.ckpt").classifier.general.state_dict()
    from matmap.export.models import build_classifier

    polish = load_classifier(out / default_cls_phases()[-1].name / "classifier.pt").state_dict()
    before = load_classifier(out / "cls_real_probe" / "classifier.pt").state_dict()
    imagenet = build_classifier(num_classes=23, pretrained=True).state_dict()
    assert all(torch.equal(v, final[k]) for k, v in polish.items())
    assert any(not torch.equal(v, before[k]) for k, v in polish.items() if k.startswith("backbone."))
    assert all(torch.equal(v, imagenet[k]) for k, v in before.items() if k.startswith("backbone."))


def test_warm_start_runs_only_the_real_context_stage(run, tmp_path):
    import onnxruntime as ort

    from matmap.export.onnx_export import read_metadata
    from matmap.mapper.classes import MINC_CLASSES

    app, data, _, onnx_dir = run
    out, export = tmp_path / "warm", tmp_path / "warm_onnx"
    result = CliRunner().invoke(app, ["train", "all", "--data", str(data), "--out", str(out), "--export", str(export),
                                      "--warm-start", str(onnx_dir), "--quick", "--threads", "1"])
    assert result.exit_code == 0, result.output + repr(result.exception)
    assert not (out / "fcn32s.pt").exists() and not (out / "classifier.pt").exists()
    assert (out / "fcn_real_2" / "fcn8s.pt").is_file() and (out / "final.ckpt").is_file()
    meta = read_metadata(export / "segmenter.onnx")
    known = json.loads(meta["known_classes"])
    assert set(known) >= {"brick", "carpet", "ceramic", "fabric", "metal", "food", "tile"} and "sky" not in known
    assert float(meta["temperature"]) > 0
    assert read_metadata(export / "classifier.onnx")["test_time_flip"] == "0"   # off by default (cls_flip_average)
    image = np.random.default_rng(0).integers(0, 256, (1, 64, 64, 3), np.uint8)
    probs = ort.InferenceSession(str(export / "segmenter.onnx"), providers=["CPUExecutionProvider"]).run(
        ["probs"], {"image": image})[0]
    unknown = [i for i, n in enumerate(MINC_CLASSES) if n not in known]
    assert probs[:, unknown].max() == 0.0


def test_eval_real_photos_calibration_and_report(run, tmp_path):
    app, data, out, onnx_dir = run
    for dataset, root in (("minc2500", data / "minc2500"), ("kth-tips", data / "kth_tips")):
        for model in ("segmenter.onnx", "classifier.onnx"):
            res = CliRunner().invoke(app, ["eval", dataset, "--model", str(onnx_dir / model), "--root", str(root),
                                           "--json", "--out", str(tmp_path / dataset / model)])
            assert res.exit_code == 0, res.output
            m = json.loads(res.output[res.output.index("{"):])
            assert m["split"] == "val" and m["samples"] > 0 and 0 <= m["accuracy"] <= 1 and 0 <= m["ece"] <= 1
            assert (tmp_path / dataset / model / "reliability.png").is_file()
    res = CliRunner().invoke(app, ["eval", "calibration", str(onnx_dir / "segmenter.onnx"),
                                   str(out / "uncalibrated" / "segmenter.onnx"), "--data", str(data), "--json"])
    assert res.exit_code == 0, res.output
    report = json.loads(res.output[res.output.index("{"):])
    assert len(report["models"]) == 2 and report["bins"] == 10
    res = CliRunner().invoke(app, ["eval", "minc2500", "--model", str(onnx_dir / "segmenter.onnx"), "--root",
                                   str(tmp_path / "nothing")])
    assert res.exit_code == 2 and "not a folder" in res.output


def test_recipe_ships_a_gated_mixture_with_the_lab_expert(run):
    """final.ckpt's classifier: general = the real-context classifier, expert = the lab expert's last
    step, its temperature and the gate fitted; calibration.json and the ONNX metadata say so."""
    import torch

    from matmap.export.models import load_checkpoint
    from matmap.export.models.mixture import ARCH
    from matmap.export.onnx_export import read_metadata
    from matmap.export.train.classify import load_classifier

    _, _, out, onnx_dir = run
    mix = load_checkpoint(out / "final.ckpt").classifier
    expert = load_classifier(out / "cls_expert_polish" / "classifier.pt").state_dict()
    assert all(torch.equal(v, mix.expert.state_dict()[k]) for k, v in expert.items())
    report = json.loads((out / "calibration.json").read_text())["mixture"]
    assert mix.expert.calibration.temperature == report["expert_temperature"]
    assert list(mix.expert.calibration.known_classes) == report["expert_known_classes"]
    assert set(report["routing"]) == {"minc2500", "kth-tips", "trashnet"}
    assert float(mix.gate.weight.detach().abs().sum()) > 0
    meta = read_metadata(onnx_dir / "classifier.onnx")
    assert meta["arch"] == ARCH and "gated mixture" in meta["training"]
    raw = read_metadata(out / "uncalibrated" / "classifier.onnx")
    assert json.loads(raw["mixture"])["expert"]["temperature"] == 1.0
