"""A real KServe V2 client (tritonclient, nobody here wrote it) against a real `uaq serve`."""

import numpy as np
import pytest
from live_server import start, stop

httpclient = pytest.importorskip("tritonclient.http")
from tritonclient.utils import InferenceServerException  # noqa: E402

from uaq_monitor import Guard  # noqa: E402

MODEL = "cartpole-energy-dqn"
TOKEN = "s3cret"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    proc, base = start(tmp_path_factory.mktemp("triton"), "--fallback-action", "0",
                       "--on-ood", "fallback", env={"UAQ_API_KEY": TOKEN})  # fmt: skip
    yield base.removeprefix("http://")
    stop(proc)


@pytest.fixture(scope="module")
def client(server):
    c = httpclient.InferenceServerClient(server, connection_timeout=5, network_timeout=5)
    yield c
    c.close()


def auth() -> dict:
    # a fresh dict per call: tritonclient adds Inference-Header-Content-Length to the dict
    # it is given, which would then go with the next request
    return {"Authorization": f"Bearer {TOKEN}"}


OBS = np.array([[0.0, 0.1, 0.0, 0.0], [3.0, 3.0, 0.3, 3.0], [0.01, -0.2, 0.02, 0.3]], np.float32)


def test_health_and_metadata(client):
    assert client.is_server_live() and client.is_server_ready()
    assert client.is_model_ready(MODEL, headers=auth())
    with pytest.raises(InferenceServerException, match="401"):  # only the probes are open
        client.get_server_metadata()
    server = client.get_server_metadata(headers=auth())
    assert server["name"] == "uaq-monitor" and "binary_tensor_data" in server["extensions"]
    meta = client.get_model_metadata(MODEL, headers=auth())
    assert meta["inputs"] == [{"name": "obs", "datatype": "FP32", "shape": [-1, 4]}]
    config = client.get_model_config(MODEL, headers=auth())
    assert config["max_batch_size"] == 1024 and config["platform"] == "onnxruntime_onnx"
    assert config["input"] == [{"name": "obs", "data_type": "TYPE_FP32", "dims": [4]}]
    assert [o["name"] for o in config["output"]] == [o["name"] for o in meta["outputs"]]


@pytest.mark.parametrize("binary", [True, False])
def test_infer_matches_the_in_process_guard(client, binary):
    guard = Guard.load(MODEL, fallback_action=0, on_ood="fallback")
    want = guard.decide_batch(OBS, q_values=True)
    inp = httpclient.InferInput("obs", list(OBS.shape), "FP32")
    inp.set_data_from_numpy(OBS, binary_data=binary)
    outputs = [httpclient.InferRequestedOutput(n, binary_data=binary)
               for n in ("q_values", "energy", "action", "in_distribution")]  # fmt: skip
    r = client.infer(MODEL, [inp], outputs=outputs, headers=auth(), request_id="7")
    assert r.get_response()["id"] == "7"
    np.testing.assert_allclose(r.as_numpy("energy"), want.energy, rtol=1e-6)
    np.testing.assert_allclose(r.as_numpy("q_values"), want.q_values, rtol=1e-6)
    assert r.as_numpy("action").tolist() == want.action.tolist()
    assert r.as_numpy("in_distribution").tolist() == want.in_distribution.tolist()


def test_requested_outputs_only(client):
    inp = httpclient.InferInput("obs", list(OBS.shape), "FP32")
    inp.set_data_from_numpy(OBS)
    r = client.infer(MODEL, [inp], outputs=[httpclient.InferRequestedOutput("energy")],
                     headers=auth())  # fmt: skip
    assert [o["name"] for o in r.get_response()["outputs"]] == ["energy"]


def test_errors_reach_the_client_as_messages(client):
    bad = httpclient.InferInput("obs", [1, 3], "FP32")
    bad.set_data_from_numpy(np.zeros((1, 3), np.float32))
    with pytest.raises(InferenceServerException, match=r"shape \[B, 4\]"):
        client.infer(MODEL, [bad], headers=auth())
    inp = httpclient.InferInput("obs", list(OBS.shape), "FP32")
    inp.set_data_from_numpy(OBS)
    with pytest.raises(InferenceServerException, match="bearer token"):
        client.infer(MODEL, [inp])
    with pytest.raises(InferenceServerException, match="not found"):
        client.infer("other", [inp], headers=auth())
    with pytest.raises(InferenceServerException, match="unknown output"):
        client.infer(MODEL, [inp], outputs=[httpclient.InferRequestedOutput("logits")],
                     headers=auth())  # fmt: skip
