"""Knowledge distillation of the classifier's TrashNet samples from the lab classifier
(export/train/real.py: distillation_loss, the teacher)."""
import pytest
import torch
import torch.nn.functional as F

from matmap.export.train.real import RealContextConfig, _teacher, distillation_loss


def _kl(teacher: torch.Tensor, student: torch.Tensor, t: float) -> torch.Tensor:
    p = torch.softmax(teacher / t, dim=1)
    return (p * (torch.log(p) - torch.log_softmax(student / t, dim=1))).sum(1) * t * t


def test_without_distilled_rows_it_is_the_label_loss():
    torch.manual_seed(0)
    s, y = torch.randn(5, 7), torch.tensor([0, 3, 6, 1, 2])
    ce = F.cross_entropy(s, y, label_smoothing=0.05)
    none = torch.zeros(5, dtype=torch.bool)
    assert torch.allclose(distillation_loss(s, y, None, none, weight=0.8, temperature=2.0), ce)
    some = torch.tensor([True, False, True, False, False])
    assert torch.allclose(distillation_loss(s, y, torch.randn(2, 7), some, weight=0.0, temperature=2.0), ce)


def test_distilled_rows_mix_label_and_teacher_by_weight():
    torch.manual_seed(1)
    s, t, y = torch.randn(4, 6), torch.randn(2, 6), torch.tensor([1, 2, 3, 4])
    rows = torch.tensor([False, True, False, True])
    ce = F.cross_entropy(s, y, label_smoothing=0.05, reduction="none")
    want = ce.clone()
    want[rows] = 0.3 * ce[rows] + 0.7 * _kl(t, s[rows], 3.0)
    got = distillation_loss(s, y, t, rows, weight=0.7, temperature=3.0)
    assert torch.allclose(got, want.mean(), atol=1e-6)


def test_a_student_equal_to_its_teacher_pays_only_for_the_other_rows():
    s, y = torch.randn(3, 5), torch.tensor([0, 1, 2])
    rows = torch.tensor([True, True, False])
    got = distillation_loss(s, y, s[rows].clone(), rows, weight=1.0, temperature=2.0)
    ce = F.cross_entropy(s, y, label_smoothing=0.05, reduction="none")
    assert torch.allclose(got, ce[2] / 3, atol=1e-6)


def test_a_gradient_step_moves_the_student_towards_the_teacher():
    teacher = torch.tensor([[4.0, 0.0, -2.0]])
    student = torch.zeros(1, 3, requires_grad=True)
    rows = torch.tensor([True])
    # the label disagrees with the teacher: with weight 1 only the teacher counts
    loss = distillation_loss(student, torch.tensor([2]), teacher, rows, weight=1.0, temperature=2.0)
    loss.backward()
    with torch.no_grad():
        moved = student - 0.5 * student.grad
    assert _kl(teacher, moved, 2.0) < _kl(teacher, student.detach(), 2.0)
    assert moved.argmax().item() == 0


@pytest.mark.parametrize("kwargs, message", [({"weight": 1.5, "temperature": 2.0}, "distill_weight"),
                                             ({"weight": 0.5, "temperature": 0.0}, "distill_temperature")])
def test_bad_settings_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        distillation_loss(torch.zeros(1, 3), torch.tensor([0]), torch.zeros(1, 3), torch.tensor([True]), **kwargs)


def test_teacher_logits_for_the_wrong_rows_are_refused():
    with pytest.raises(ValueError, match="2 distilled rows"):
        distillation_loss(torch.zeros(3, 4), torch.tensor([0, 1, 2]), torch.zeros(3, 4),
                          torch.tensor([True, False, True]), weight=0.5, temperature=2.0)


def test_the_teacher_is_a_frozen_copy_of_the_init_classifier(tmp_path):
    from matmap.export.models import build_classifier

    init = build_classifier(num_classes=23, pretrained=False)
    cfg = RealContextConfig(data_root=tmp_path, out_dir=tmp_path, warm_start=None)
    teacher = _teacher(cfg, init)
    assert not teacher.training and all(not p.requires_grad for p in teacher.parameters())
    with torch.no_grad():
        init.fc.weight.add_(1.0)       # the student trains on: the teacher must not follow
    assert not torch.equal(teacher.fc.weight, init.fc.weight)


def test_a_distilling_recipe_without_a_teacher_is_refused(tmp_path):
    cfg = RealContextConfig(data_root=tmp_path, out_dir=tmp_path, warm_start=None)
    with pytest.raises(ValueError, match="no teacher"):
        _teacher(cfg, None)


def test_the_teacher_from_an_onnx_file_has_its_weights(tmp_path):
    from matmap.export.models import build_classifier
    from matmap.export.onnx_export import contract_metadata, export_classifier

    torch.manual_seed(2)
    model = build_classifier(num_classes=23, pretrained=False).eval()
    meta = contract_metadata(arch="effnet_lite0_classifier", crf_iterations=0, training="test")
    path = export_classifier(model, tmp_path / "classifier.onnx", metadata=meta, example_size=(64, 64))
    cfg = RealContextConfig(data_root=tmp_path, out_dir=tmp_path, warm_start=None, cls_teacher=path)
    teacher = _teacher(cfg, init=None)
    x = torch.randint(0, 256, (2, 3, 64, 64)).float()
    with torch.no_grad():
        assert torch.allclose(teacher(x), model(x), atol=1e-4)


@pytest.fixture(scope="module")
def fake_data(tmp_path_factory):
    from matmap.export.data.fakes import write_kth_tips, write_minc2500, write_smdra, write_trashnet

    data = tmp_path_factory.mktemp("distill") / "data"
    write_smdra(data / "smdra", n_images=6)
    write_trashnet(data / "trashnet", per_class=2)
    write_minc2500(data / "minc2500")
    write_kth_tips(data / "kth_tips")
    return data


def _one_phase(data, out, teacher, weight, monkeypatch):
    from dataclasses import replace

    from matmap.export.models import build_classifier
    from matmap.export.train.real import finetune_classifier, trashnet_distill_phase

    phase = replace(trashnet_distill_phase(), epochs=1, iters=3, distill_weight=weight,
                    shares={"trashnet": 1.0})          # every sample distilled
    torch.manual_seed(0)
    start = build_classifier(num_classes=23, pretrained=False)
    cfg = RealContextConfig(data_root=data, out_dir=out, warm_start=None, cls_init="previous", cls_size=64,
                            cls_batch=4, max_trashnet=12, max_real=6, cls_phases=(phase,))
    # the teacher under test, not a copy of the start
    monkeypatch.setattr("matmap.export.train.real._teacher", lambda cfg, init: teacher)
    return finetune_classifier(cfg, init=start).state_dict()


def test_the_teacher_changes_what_the_student_learns_only_when_weighted(fake_data, tmp_path, monkeypatch):
    from matmap.export.models import build_classifier

    teachers = []
    for seed in (1, 2):
        torch.manual_seed(seed)
        teachers.append(build_classifier(num_classes=23, pretrained=False).eval())
    a = _one_phase(fake_data, tmp_path / "a", teachers[0], 0.8, monkeypatch)
    b = _one_phase(fake_data, tmp_path / "b", teachers[1], 0.8, monkeypatch)
    assert any(not torch.equal(a[k], b[k]) for k in a if k.startswith("fc."))
    c = _one_phase(fake_data, tmp_path / "c", teachers[0], 0.0, monkeypatch)
    d = _one_phase(fake_data, tmp_path / "d", teachers[1], 0.0, monkeypatch)
    assert all(torch.equal(c[k], d[k]) for k in c)


def test_soft_targets_come_from_the_teacher_or_the_phase_start_by_row():
    from matmap.export.train.real import _teacher_logits

    teacher = lambda x: torch.full((len(x), 3), 1.0)        # noqa: E731
    start = lambda x: torch.full((len(x), 3), -1.0)         # noqa: E731
    taught = torch.tensor([True, False, False, True])
    kept = torch.tensor([False, True, False, False])
    z = _teacher_logits(torch.zeros(4, 3, 8, 8), taught, kept, teacher, start)
    assert z.shape == (4, 3)
    assert torch.equal(z[:, 0], torch.tensor([1.0, -1.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="no network"):
        _teacher_logits(torch.zeros(4, 3, 8, 8), taught, kept, teacher, None)


def test_a_source_both_distilled_and_retained_is_refused(fake_data, tmp_path):
    from dataclasses import replace

    from matmap.export.models import build_classifier
    from matmap.export.train.real import finetune_classifier, trashnet_distill_phase

    phase = replace(trashnet_distill_phase(), epochs=1, iters=1, retain_sources=("trashnet", "minc"))
    cfg = RealContextConfig(data_root=fake_data, out_dir=tmp_path, warm_start=None, cls_init="previous", cls_size=64,
                            cls_batch=4, max_trashnet=12, max_real=6, cls_phases=(phase,))
    model = build_classifier(num_classes=23, pretrained=False)
    with pytest.raises(ValueError, match=r"\['trashnet'\] are both distilled"):
        finetune_classifier(cfg, init=model)
