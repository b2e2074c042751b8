"""What the model says it knows (known classes, per-class validation, calibration) reaches
GetModelInfo, and a session's default measurement confidence is the model's own."""
import json

import numpy as np
import pytest

from svc_helpers import make_settings, start_server
from svc_tiny_model import build_model_dir

from matmap.mapper.classes import MINC_CLASSES
from matmap.mapper.geometry import Intrinsics
from matmap.client import MatmapClient
from matmap.service.model_knowledge import read_knowledge

KNOWN = ["brick", "carpet", "metal", "wood"]
META = {"known_classes": json.dumps(KNOWN), "temperature": "1.75", "measurement_confidence": "0.35",
        "class_validation": json.dumps({"brick": {"accuracy": 0.91, "samples": 125, "data": "minc2500 val"},
                                        "metal": {"accuracy": 0.8, "samples": 18, "data": "kth-tips val"}}),
        "validation": json.dumps({"minc2500_val": {"accuracy": 0.9, "ece": 0.04}}),
        "class_temperatures": json.dumps({"brick": 0.7, "metal": 2.5})}


def test_read_knowledge_defaults_and_values():
    plain = read_knowledge({}, list(MINC_CLASSES))
    assert all(c.trained for c in plain.classes) and plain.temperature == 1.0 and plain.measurement_confidence == 1.0
    k = read_knowledge(META, list(MINC_CLASSES))
    assert [c.name for c in k.classes if c.trained] == KNOWN
    assert k.known_indices == tuple(MINC_CLASSES.index(n) for n in KNOWN)
    brick = k.classes[MINC_CLASSES.index("brick")]
    assert (brick.validation_accuracy, brick.validation_samples, brick.validation_data) == (0.91, 125, "minc2500 val")
    assert k.classes[MINC_CLASSES.index("wood")].validation_accuracy is None
    assert (k.temperature, k.measurement_confidence) == (1.75, 0.35)


@pytest.mark.parametrize("meta, message", [
    ({"known_classes": "[not json"}, "'known_classes' is not JSON"),
    ({"known_classes": json.dumps(["unobtainium"])}, "names classes the model lacks"),
    ({"known_classes": json.dumps({"a": 1})}, "JSON list of class names"),
    ({"measurement_confidence": "1.5"}, "must be \\(0, 1.0\\]"),
    ({"temperature": "-1"}, "'temperature' must be > 0"),
    ({"temperature": "hot"}, "not a number"),
    ({"class_validation": "[]"}, "must be a JSON object"),
])
def test_read_knowledge_rejects_malformed_metadata(meta, message):
    with pytest.raises(ValueError, match=message):
        read_knowledge(meta, list(MINC_CLASSES))


@pytest.fixture(scope="module")
def knowing_server(tmp_path_factory):
    model_dir = build_model_dir(tmp_path_factory.mktemp("knowing_model"), extra_metadata=META)
    server, port = start_server(make_settings(model_dir, tmp_path_factory.mktemp("snapshots")))
    assert server.wait_ready(30), server.state.load_error
    yield port
    server.stop()


def test_model_info_lists_trained_classes_and_their_validation(knowing_server):
    with MatmapClient(f"127.0.0.1:{knowing_server}", timeout_s=30) as client:
        info = client.model_info()
    rows = {c.name: c for c in info.class_info}
    assert list(rows) == list(MINC_CLASSES)
    assert sorted(n for n, c in rows.items() if c.trained) == sorted(KNOWN)
    assert rows["brick"].has_validation and rows["brick"].validation_accuracy == pytest.approx(0.91)
    assert rows["brick"].validation_samples == 125 and rows["brick"].validation_data == "minc2500 val"
    assert rows["wood"].trained and not rows["wood"].has_validation
    assert not rows["sky"].trained
    assert info.temperature == pytest.approx(1.75)
    assert rows["brick"].temperature == pytest.approx(0.7) and rows["metal"].temperature == pytest.approx(2.5)
    assert rows["carpet"].temperature == 0.0   # 0: the model's one temperature applies
    assert info.default_measurement_confidence == pytest.approx(0.35)
    assert json.loads(info.validation_json)["minc2500_val"]["ece"] == 0.04


def test_session_default_measurement_confidence_is_the_models(knowing_server):
    intr = Intrinsics(width=64, height=48, fx=50.0, fy=50.0, cx=31.5, cy=23.5)
    with MatmapClient(f"127.0.0.1:{knowing_server}", timeout_s=30) as client:
        default = client.create_session(intr)
        explicit = client.create_session(intr, measurement_confidence=0.9)
        configs = {s.session_id: s.config for s in client.list_sessions()}
        assert configs[default].measurement_confidence == pytest.approx(0.35)
        assert configs[explicit].measurement_confidence == pytest.approx(0.9)
        for sid in (default, explicit):
            client.close_session(sid)


def test_a_model_without_knowledge_metadata_keeps_the_old_defaults(client):
    info = client.model_info()
    assert all(c.trained for c in info.class_info) and info.temperature == 1.0
    assert info.default_measurement_confidence == 1.0


from svc_fixtures import client, running, tiny_model_dir  # noqa: E402,F401  (fixtures)
