"""The retry policy lives in the channel's service config: gRPC itself resends a call answered
UNAVAILABLE (and nothing else). A fake in-process server counts the attempts."""
from __future__ import annotations

import json
import threading
from concurrent import futures

import grpc
import pytest

from matmap.client import MatmapClient, MatmapError, RetryPolicy
from matmap.client._common import channel_options
from matmap.v1 import segmentation_pb2, segmentation_pb2_grpc


class Flaky(segmentation_pb2_grpc.SegmentationServicer):
    def __init__(self, failures: int, code: grpc.StatusCode) -> None:
        self.failures, self.code, self.calls = failures, code, 0
        self.lock = threading.Lock()

    def GetModelInfo(self, request, context):
        with self.lock:
            self.calls += 1
            failing = self.calls <= self.failures
        if failing:
            context.abort(self.code, "not now")
        return segmentation_pb2.ModelInfo(arch="fake", working_width=7)


@pytest.fixture()
def flaky():
    servers = []

    def start(failures: int, code: grpc.StatusCode = grpc.StatusCode.UNAVAILABLE):
        servicer = Flaky(failures, code)
        server = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
        segmentation_pb2_grpc.add_SegmentationServicer_to_server(servicer, server)
        port = server.add_insecure_port("127.0.0.1:0")
        server.start()
        servers.append(server)
        return servicer, f"127.0.0.1:{port}"

    yield start
    for server in servers:
        server.stop(0)


def test_unavailable_is_retried_by_grpc(flaky):
    servicer, target = flaky(failures=2)
    with MatmapClient(target, timeout_s=10) as client:
        assert client.model_info().working_width == 7
    assert servicer.calls == 3


def test_retries_stop_at_max_attempts(flaky):
    servicer, target = flaky(failures=10)
    with MatmapClient(target, timeout_s=10, retry=RetryPolicy(max_attempts=3, initial_backoff_s=0.01)) as client:
        with pytest.raises(MatmapError) as err:
            client.model_info()
    assert err.value.code() == grpc.StatusCode.UNAVAILABLE and err.value.retryable
    assert servicer.calls == 3


def test_other_codes_and_disabled_retry_are_not_resent(flaky):
    servicer, target = flaky(failures=1, code=grpc.StatusCode.NOT_FOUND)
    with MatmapClient(target, timeout_s=10) as client, pytest.raises(MatmapError) as err:
        client.model_info()
    assert err.value.code() == grpc.StatusCode.NOT_FOUND and servicer.calls == 1
    servicer, target = flaky(failures=1)
    with MatmapClient(target, timeout_s=10, retry=None) as client, pytest.raises(MatmapError):
        client.model_info()
    assert servicer.calls == 1


def test_service_config_names_every_service_and_only_unavailable():
    options = dict(channel_options(1 << 20, RetryPolicy(), None))
    config = json.loads(options["grpc.service_config"])
    (method,) = config["methodConfig"]
    assert {n["service"] for n in method["name"]} == {"matmap.v1.Segmentation", "matmap.v1.Mapping",
                                                      "grpc.health.v1.Health"}
    assert method["retryPolicy"]["retryableStatusCodes"] == ["UNAVAILABLE"]
    assert method["retryPolicy"]["maxAttempts"] == 4 and options["grpc.enable_retries"] == 1
