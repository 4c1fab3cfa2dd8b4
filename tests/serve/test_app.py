import gc
import json

import numpy as np
import pytest
from calibration_copy import copy_calibration
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from uaq_monitor.artifact import bundled_dir
from uaq_monitor.errors import ConfigError
from uaq_monitor.serve import Settings, create_app

ID = [0.0, 0.1, 0.0, 0.0]
FAR = [5.0, 5.0, 5.0, 5.0]


@pytest.fixture
def client():
    with TestClient(create_app(Settings(fallback_action=0, on_ood="fallback"))) as c:
        yield c


def sample(client, metric, **labels):
    from prometheus_client.parser import text_string_to_metric_families

    for fam in text_string_to_metric_families(client.get("/metrics").text):
        for s in fam.samples:
            if s.name == metric and all(s.labels.get(k) == v for k, v in labels.items()):
                return s.value
    return None


def test_act_single_and_batch(client):
    r = client.post("/v1/act", json={"observation": ID})
    assert r.status_code == 200
    body = r.json()
    (d,) = body["decisions"]
    assert d["in_distribution"] and d["action"] == d["requested_action"]
    assert body["model"]["name"] == "cartpole-energy-dqn" and len(body["model"]["sha256"]) == 64
    r = client.post("/v1/act", json={"observations": [ID, FAR]})
    far = r.json()["decisions"][1]
    assert (far["in_distribution"], far["fallback_used"], far["action"]) == (False, True, 0)
    # [5, 5, 5, 5] is far outside the bundled calibration's bounds, and scores low too
    assert far["reason"] == "out_of_bounds" and far["energy"] < body["threshold"]


def test_non_finite_components_are_fallback_decisions_not_errors(client):
    raw = b'{"observations": [[NaN, 0, 0, 0], [0, Infinity, 0, 0], [0, 0, null, 0]]}'
    r = client.post("/v1/act", content=raw, headers={"content-type": "application/json"})
    assert r.status_code == 200
    for d in r.json()["decisions"]:
        assert d["reason"] == "non_finite_observation" and d["action"] == 0
        assert d["energy"] is None and d["fallback_used"]
    assert sample(client, "uaq_decisions_total", outcome="ood") == 3.0


@pytest.mark.parametrize(
    ("body", "status", "message"),
    [
        ({"observation": [0.0, 0.1]}, 422, "shape [4], got [2]"),
        ({"observation": ["a", 0, 0, 0]}, 422, "numbers or null"),
        ({"observation": [True, 0, 0, 0]}, 422, "numbers or null"),
        ({"observations": [ID, [0, 0]]}, 422, "ragged"),
        ({"observation": ID, "observations": [ID]}, 422, "exactly one"),
        ({}, 422, "exactly one"),
        ({"obs": ID}, 422, "obs"),
        ({"observations": [ID] * 1025}, 413, "max_batch 1024"),
    ],
)
def test_bad_input_is_a_4xx_naming_what_was_expected(client, body, status, message):
    r = client.post("/v1/act", json=body)
    assert r.status_code == status and message in r.json()["detail"]


def test_malformed_and_oversize_bodies(client):
    r = client.post("/v1/act", content=b"{nope", headers={"content-type": "application/json"})
    assert r.status_code == 422 and "JSON" in r.json()["detail"]
    big = json.dumps({"observations": [ID] * 200_000}).encode()
    r = client.post("/v1/act", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413


def test_score_models_and_health(client):
    r = client.post("/v1/score", json={"observations": [ID, FAR]})
    e = r.json()["energies"]
    assert e[0] > r.json()["threshold"] > e[1]
    m = client.get("/v1/models").json()
    assert m["metadata"]["score_direction"] == "higher_is_in_distribution"
    assert m["calibration"]["tpr_target"] == 0.95
    assert client.get("/healthz").json() == {"status": "ok"}
    assert client.get("/readyz").status_code == 200
    assert client.get("/openapi.json").status_code == 200


def test_open_inference_protocol(client):
    assert client.get("/v2/health/live").status_code == 200
    assert client.get("/v2/health/ready").json() == {"ready": True}
    meta = client.get("/v2/models/cartpole-energy-dqn").json()
    assert meta["inputs"][0] == {"name": "obs", "datatype": "FP32", "shape": [-1, 4]}
    assert client.get("/v2/models/cartpole-energy-dqn/ready").status_code == 200
    assert client.get("/v2/models/other").status_code == 404
    req = {"inputs": [{"name": "obs", "shape": [2, 4], "datatype": "FP32", "data": ID + FAR}]}
    out = {t["name"]: t for t in client.post("/v2/models/cartpole-energy-dqn/infer",
                                             json=req).json()["outputs"]}  # fmt: skip
    assert out["in_distribution"]["data"] == [True, False]
    assert out["q_values"]["shape"] == [2, 2] and out["action"]["datatype"] == "INT64"
    # the protocol's error body, {"error": ...}, with 400 for a bad request
    bad = {"inputs": [{"name": "obs", "shape": [1, 3], "datatype": "FP32", "data": [0, 0, 0]}]}
    r = client.post("/v2/models/cartpole-energy-dqn/infer", json=bad)
    assert r.status_code == 400 and "[B, 4]" in r.json()["error"]
    twice = {"inputs": [req["inputs"][0], req["inputs"][0]]}
    r = client.post("/v2/models/cartpole-energy-dqn/infer", json=twice)
    assert r.status_code == 400 and "exactly one input" in r.json()["error"]
    wrong = {"inputs": [{"name": "obs", "shape": [1, 4], "datatype": "BYTES", "data": ID}]}
    assert client.post("/v2/models/cartpole-energy-dqn/infer", json=wrong).status_code == 400
    assert client.get("/v2/models/other").json()["error"].startswith("model 'other' not found")
    assert "error" in client.get("/v2/no/such/route").json()
    server = client.get("/v2").json()
    assert server["name"] == "uaq-monitor" and server["extensions"] == ["binary_tensor_data"]


def test_v2_infer_accepts_what_the_protocol_allows(client):
    url = "/v2/models/cartpole-energy-dqn/infer"
    flat = {"inputs": [{"name": "obs", "shape": [2, 4], "datatype": "FP32", "data": ID + FAR}]}
    want = client.post(url, json=flat).json()["outputs"]
    nested = {"inputs": [{**flat["inputs"][0], "data": [ID, FAR]}]}
    assert client.post(url, json=nested).json()["outputs"] == want
    # no Content-Type at all (tritonclient sends none): still JSON
    raw = json.dumps(flat).encode()
    r = client.post(url, content=raw, headers={"content-type": ""})
    assert r.status_code == 200 and r.json()["outputs"] == want
    # integer datatypes are cast to float32 (uint8 frames may be sent as UINT8)
    ints = {"inputs": [{"name": "obs", "shape": [1, 4], "datatype": "INT32", "data": [0, 0, 0, 0]}]}
    assert client.post(url, json=ints).status_code == 200
    # the requested outputs only, in the requested order
    only = {**flat, "outputs": [{"name": "action"}, {"name": "energy"}]}
    names = [o["name"] for o in client.post(url, json=only).json()["outputs"]]
    assert names == ["action", "energy"]
    r = client.post(url, json={**flat, "outputs": [{"name": "nope"}]})
    assert r.status_code == 400 and "unknown output" in r.json()["error"]
    # binary tensor data in and out
    header = json.dumps({"inputs": [{"name": "obs", "shape": [2, 4], "datatype": "FP32",
                                     "parameters": {"binary_data_size": 32}}],
                         "parameters": {"binary_data_output": True}}).encode()  # fmt: skip
    body = header + np.array([ID, FAR], "<f4").tobytes()
    length = {"Inference-Header-Content-Length": str(len(header))}
    r = client.post(url, content=body, headers=length)
    assert r.status_code == 200
    n = int(r.headers["inference-header-content-length"])
    head = json.loads(r.content[:n])
    sizes = [o["parameters"]["binary_data_size"] for o in head["outputs"]]
    at = n + sizes[0]  # outputs in order: q_values, energy, ...
    energy = np.frombuffer(r.content[at : at + sizes[1]], "<f4")
    assert energy.tolist() == pytest.approx([o for o in want if o["name"] == "energy"][0]["data"])
    short = header + b"\0" * 8
    r = client.post(url, content=short, headers=length)
    assert r.status_code == 400 and "binary" in r.json()["error"]


def test_metrics(client):
    client.post("/v1/act", json={"observations": [ID, ID, FAR]})
    assert sample(client, "uaq_decisions_total", outcome="in_distribution") == 2.0
    assert sample(client, "uaq_decisions_total", outcome="ood") == 1.0
    assert sample(client, "uaq_fallbacks_total") == 1.0
    thr = sample(client, "uaq_threshold")
    assert sample(client, "uaq_energy_bucket", le=str(round(thr, 6))) is not None  # an edge
    assert sample(client, "uaq_energy_count") == 3.0
    assert sample(client, "uaq_model_info", name="cartpole-energy-dqn") == 1.0
    assert sample(client, "uaq_request_duration_seconds_count", endpoint="/v1/act") >= 1.0


def test_bearer_token(tmp_path):
    key = tmp_path / "key"
    key.write_text("s3cret\n")
    with TestClient(create_app(Settings(api_key_file=key))) as c:
        assert c.post("/v1/act", json={"observation": ID}).status_code == 401
        bad = {"Authorization": "Bearer wrong"}
        assert c.post("/v1/act", json={"observation": ID}, headers=bad).status_code == 401
        good = {"Authorization": "Bearer s3cret"}
        assert c.post("/v1/act", json={"observation": ID}, headers=good).status_code == 200
        assert c.get("/v2/models/cartpole-energy-dqn", headers=good).status_code == 200
        assert c.get("/v2/models/cartpole-energy-dqn").status_code == 401
        # the token is checked before the body is read: malformed JSON without it is a 401
        r = c.post("/v2/models/cartpole-energy-dqn/infer", content=b"{not json")
        assert r.status_code == 401 and "bearer token" in r.json()["error"]
        assert c.get("/healthz").status_code == 200 and c.get("/metrics").status_code == 200


PROBES = ["/healthz", "/readyz", "/v2/health/live", "/v2/health/ready"]
CLOSED = ["/v2", "/v2/models/cartpole-energy-dqn", "/v1/models", "/docs", "/openapi.json"]


@pytest.mark.parametrize("open_paths,open_now", [
    (None, PROBES),  # the default: the probes answer without the token, nothing else does
    ([], []),  # closed probes (the Deployment's probes then send the token)
    (["/healthz", "/docs", "/openapi.json"], ["/healthz", "/docs", "/openapi.json"]),
])  # fmt: skip
def test_with_a_key_only_the_open_paths_answer_without_it(open_paths, open_now):
    extra = {} if open_paths is None else {"open_paths": open_paths}
    with TestClient(create_app(Settings(api_key="k", **extra))) as c:
        for path in PROBES + CLOSED:
            want = 200 if path in open_now else 401
            assert c.get(path).status_code == want, path
            assert c.get(path, headers={"Authorization": "Bearer k"}).status_code == 200, path
        r = c.get("/v2")
        if r.status_code == 401:  # V2 paths answer in V2's error shape
            assert r.json() == {"error": "missing or wrong bearer token"}
            assert r.headers["www-authenticate"] == "Bearer"


def test_open_paths_come_from_the_environment(monkeypatch):
    monkeypatch.setenv("UAQ_OPEN_PATHS", '["/healthz"]')
    assert Settings().open_paths == ["/healthz"]


def test_hot_reload_rejects_a_bad_pair_and_keeps_serving(tmp_path):
    model = tmp_path / "model.onnx"
    model.write_bytes((bundled_dir() / "cartpole-energy-dqn" / "model.onnx").read_bytes())
    cal = tmp_path / "calibration.json"
    copy_calibration(bundled_dir() / "cartpole-energy-dqn" / "calibration.json", cal)
    s = Settings(model=str(model), calibration=cal, api_key="k", admin_reload=True)
    auth = {"Authorization": "Bearer k"}
    with TestClient(create_app(s)) as c:
        served = c.post("/v1/act", json={"observation": ID}, headers=auth).json()["model"]
        assert c.post("/admin/reload").status_code == 401
        assert c.post("/admin/reload", headers=auth).status_code == 200
        model.write_bytes(b"corrupt")  # a bad model arrives on disk
        r = c.post("/admin/reload", headers=auth)
        assert r.status_code == 409 and "not a loadable ONNX model" in r.json()["detail"]
        assert c.post("/v1/act", json={"observation": ID}, headers=auth).status_code == 200
        model.write_bytes((bundled_dir() / "cartpole-dqn" / "model.onnx").read_bytes())
        r = c.post("/admin/reload", headers=auth)  # the old calibration does not pair with it
        assert r.status_code == 409 and "recalibrate" in r.json()["detail"]
        r = c.post("/v1/act", json={"observation": ID}, headers=auth)
        assert r.status_code == 200 and r.json()["model"] == served  # the old pair serves on
    with pytest.raises(ConfigError, match="api_key"):
        create_app(Settings(admin_reload=True))
    with TestClient(create_app(Settings())) as c:
        assert c.post("/admin/reload").status_code == 404  # off by default


def test_served_name_comes_from_the_metadata_or_the_setting(tmp_path, monkeypatch):
    folder = tmp_path / "models"  # the Kubernetes deployment's mount
    folder.mkdir()
    (folder / "model.onnx").write_bytes(
        (bundled_dir() / "cartpole-energy-dqn" / "model.onnx").read_bytes()
    )
    monkeypatch.chdir(folder)
    for model in (str(folder / "model.onnx"), "model.onnx"):  # also the README's ./model.onnx
        with TestClient(create_app(Settings(model=model, threshold=0.0))) as c:
            name = c.get("/v1/models").json()["model"]["name"]
            assert name == "energy-dqn-cartpole-v1"
            assert c.get(f"/v2/models/{name}").status_code == 200
    with TestClient(
        create_app(Settings(model="model.onnx", model_name="pole", threshold=0.0))
    ) as c:
        assert c.get("/v2/models/pole/ready").status_code == 200
        assert 'uaq_model_info{algorithm="energy-dqn",name="pole"' in c.get("/metrics").text
    with pytest.raises(ValueError, match="model_name"):
        Settings(model_name="bad name/")


def test_a_reload_to_another_observation_shape_is_rejected(tmp_path):
    model = tmp_path / "m.onnx"
    model.write_bytes((bundled_dir() / "cartpole-energy-dqn" / "model.onnx").read_bytes())
    s = Settings(model=str(model), threshold=0.0, api_key="k", admin_reload=True)
    auth = {"Authorization": "Bearer k"}
    with TestClient(create_app(s)) as c:
        model.write_bytes((bundled_dir() / "chain-energy-dqn" / "model.onnx").read_bytes())
        r = c.post("/admin/reload", headers=auth)
        assert r.status_code == 409 and "clients would fail" in r.json()["detail"]
        assert c.post("/v1/act", json={"observation": ID}, headers=auth).status_code == 200
        assert c.get("/readyz").status_code == 200


def test_an_allowed_reload_to_another_shape_moves_the_limits_and_the_schema(tmp_path):
    """chain-energy-dqn (observations [1]) -> cartpole-energy-dqn ([4]) with
    reload_new_shape: the body limit, the parsers and the OpenAPI request schema are the new
    model's (a full CartPole batch fits; the old limit was sized for the chain's)."""
    model = tmp_path / "m.onnx"
    model.write_bytes((bundled_dir() / "chain-energy-dqn" / "model.onnx").read_bytes())
    s = Settings(model=str(model), threshold=0.0, api_key="k", admin_reload=True,
                 reload_new_shape=True)  # fmt: skip
    auth = {"Authorization": "Bearer k"}
    row = [-1.2345678901234567e-05] * 4  # 24 characters a number
    batch = {"observations": [row] * 1024}
    with TestClient(create_app(s)) as c:
        chain_limit = c.app.max_body_bytes
        assert len(json.dumps(batch)) > chain_limit  # too big for the chain model's limit
        model.write_bytes((bundled_dir() / "cartpole-energy-dqn" / "model.onnx").read_bytes())
        assert c.post("/admin/reload", headers=auth).status_code == 200  # asked for explicitly
        assert c.app.max_body_bytes == s.body_limit(4) > chain_limit
        r = c.post("/v1/act", json=batch, headers=auth)
        assert r.status_code == 200 and len(r.json()["decisions"]) == 1024
        assert c.post("/v1/act", json={"observation": [0.5]}, headers=auth).status_code == 422
        doc = c.get("/openapi.json", headers=auth).json()
        schema = json.dumps(doc["paths"]["/v1/act"]["post"]["requestBody"])
        assert '"minItems": 4' in schema and '"minItems": 1,' not in schema


def test_scores_are_not_counted_as_decisions(client):
    client.post("/v1/score", json={"observations": [ID, FAR]})
    assert sample(client, "uaq_decisions_total", outcome="in_distribution") == 0.0
    assert sample(client, "uaq_energy_count") == 2.0  # the energies are still observed
    client.post("/v1/act", json={"observation": ID})
    assert sample(client, "uaq_decisions_total", outcome="in_distribution") == 1.0


def test_scoring_decides_nothing():
    """/v1/score runs the model only: the Guard counts no decision and no fallback runs,
    and the energies are those of the decisions."""
    calls = []
    with TestClient(create_app(Settings(fallback_action=0, on_ood="fallback"))) as c:
        guard = c.app.state.uaq.guard
        guard.fallback_policy = lambda obs: calls.append(obs) or 0
        before = dict(guard.counts)
        body = json.dumps({"observations": [ID, FAR, [None] * 4]})  # null: not a number
        r = c.post("/v1/score", content=body)
        assert r.status_code == 200
        assert guard.counts == before and calls == []
        energies = r.json()["energies"]
        assert energies[2] is None  # not finite: not scored
        decided = guard.decide_batch(np.array([ID, FAR], np.float32))
        np.testing.assert_allclose(energies[:2], decided.energy, rtol=1e-6)


def test_a_calibration_whose_threshold_is_not_a_number_is_a_409_on_reload(tmp_path):
    import json as _json

    model, cal = tmp_path / "model.onnx", tmp_path / "calibration.json"
    model.write_bytes((bundled_dir() / "cartpole-energy-dqn" / "model.onnx").read_bytes())
    copy_calibration(bundled_dir() / "cartpole-energy-dqn" / "calibration.json", cal)
    good = cal.read_text()
    s = Settings(model=str(model), calibration=cal, api_key="k", admin_reload=True)
    auth = {"Authorization": "Bearer k"}
    with TestClient(create_app(s)) as c:
        for bad in ("abc", None, [1.0], True):
            cal.write_text(_json.dumps({**_json.loads(good), "threshold": bad}))
            r = c.post("/admin/reload", headers=auth)
            assert r.status_code == 409 and "not a finite number" in r.json()["detail"]
        assert c.post("/v1/act", json={"observation": ID}, headers=auth).status_code == 200


def test_metrics_can_require_their_own_token():
    with TestClient(create_app(Settings(api_key="k", metrics_api_key="m"))) as c:
        assert c.get("/metrics").status_code == 401
        assert c.get("/metrics", headers={"Authorization": "Bearer k"}).status_code == 401
        r = c.get("/metrics", headers={"Authorization": "Bearer m"})
        assert r.status_code == 200 and "uaq_decisions_total" in r.text
    with TestClient(create_app(Settings(api_key="k"))) as c:
        assert c.get("/metrics").status_code == 200  # default: open for the scrape


def test_a_reload_moves_the_energy_histogram_to_the_new_models_buckets(tmp_path):
    from uaq_monitor.runtime.calibration import Calibration

    model, cal = tmp_path / "model.onnx", tmp_path / "calibration.json"

    def put(name):
        model.write_bytes((bundled_dir() / name / "model.onnx").read_bytes())
        copy_calibration(bundled_dir() / name / "calibration.json", cal)

    def edges(c) -> set[float]:
        text = c.get("/metrics").text
        return {float(line.split('le="')[1].split('"')[0]) for line in text.splitlines()
                if line.startswith("uaq_energy_bucket") and "+Inf" not in line}  # fmt: skip

    put("cartpole-energy-dqn")
    s = Settings(model=str(model), calibration=cal, api_key="k", admin_reload=True)
    with TestClient(create_app(s)) as c:
        first = Calibration.load(cal).threshold
        assert round(first, 6) in edges(c)
        put("cartpole-dqn")
        assert c.post("/admin/reload", headers={"Authorization": "Bearer k"}).status_code == 200
        second = Calibration.load(cal).threshold
        assert round(second, 6) in edges(c) and round(first, 6) not in edges(c)


def test_every_post_is_timed_and_counted_by_status_and_the_edges_label_decodes():
    """A 422 and a 401 count as much as a 200, V2 infer is timed too, and the energy
    histogram's edges label has an info series that lists the edges."""
    with TestClient(create_app(Settings(api_key="k"))) as c:
        auth = {"Authorization": "Bearer k"}
        assert c.post("/v1/act", json={"observation": ID}, headers=auth).status_code == 200
        assert c.post("/v1/act", json={"observation": [1, 2]}, headers=auth).status_code == 422
        assert c.post("/v1/act", json={"observation": ID}).status_code == 401
        url = "/v2/models/cartpole-energy-dqn/infer"
        v2 = {"inputs": [{"name": "obs", "shape": [1, 4], "datatype": "FP32", "data": ID}]}
        assert c.post(url, json=v2, headers=auth).status_code == 200
        assert c.post("/v1/nope", json={}, headers=auth).status_code == 404

        def count(endpoint, code):
            return sample(c, "uaq_requests_total", endpoint=endpoint, code=code)

        assert (count("/v1/act", "200"), count("/v1/act", "422"), count("/v1/act", "401")) == (
            1.0, 1.0, 1.0)  # fmt: skip
        assert count("infer", "200") == 1.0 and count("other", "404") == 1.0
        assert sample(c, "uaq_request_duration_seconds_count", endpoint="/v1/act") == 3.0
        assert sample(c, "uaq_request_duration_seconds_count", endpoint="infer") == 1.0
        text = c.get("/metrics").text
        assert "_created" not in text
        edges = next(s for f in text_string_to_metric_families(text) for s in f.samples
                     if s.name == "uaq_energy_edges_info")  # fmt: skip
        thr = sample(c, "uaq_threshold")
        assert f"{thr:g}" in edges.labels["buckets"].split(",")
        bucket_label = next(s for f in text_string_to_metric_families(text) for s in f.samples
                            if s.name == "uaq_energy_bucket").labels["edges"]  # fmt: skip
        assert edges.labels["edges"] == bucket_label


@pytest.mark.parametrize(("inp", "extra", "needle"), [
    ({"datatype": "INT64", "data": [0.5, 0, 0, 0]}, b"", "datatype INT64 cannot hold 0.5"),
    ({"datatype": "UINT8", "data": [256, 0, 0, 0]}, b"", "datatype UINT8 cannot hold 256"),
    ({"datatype": "FP32", "parameters": {"binary_data_size": 16}}, b"\0" * 32,
     "16 binary bytes after its inputs'"),
    ({"datatype": "FP32", "data": ID, "parameters": {"binary_data_size": 16}}, b"\0" * 16,
     "not both"),
])  # fmt: skip
def test_v2_refuses_what_triton_refuses(client, inp, extra, needle):
    header = json.dumps({"inputs": [{"name": "obs", "shape": [1, 4], **inp}]}).encode()
    headers = {"Inference-Header-Content-Length": str(len(header))} if extra else {}
    r = client.post("/v2/models/cartpole-energy-dqn/infer", content=header + extra,
                    headers=headers)  # fmt: skip
    assert r.status_code == 400 and needle in r.json()["error"], r.text


def test_v2_integer_data_that_is_integral_is_taken(client):
    body = {"inputs": [{"name": "obs", "shape": [1, 4], "datatype": "INT64",
                        "data": [0.0, 1, 0, 0]}]}  # fmt: skip
    assert client.post("/v2/models/cartpole-energy-dqn/infer", json=body).status_code == 200


def test_start_up_is_frozen_out_of_the_collector_until_a_reload_or_the_end():
    """While serving, what start-up made is out of the cyclic collector's walks; a reload
    (whose old model may be garbage now) and the shutdown hand it back, so nothing leaks."""
    s = Settings(api_key="k", admin_reload=True)
    with TestClient(create_app(s)) as c:
        assert gc.get_freeze_count() > 0
        assert c.post("/admin/reload", headers={"Authorization": "Bearer k"}).status_code == 200
        assert gc.get_freeze_count() == 0
    with TestClient(create_app(Settings())):
        assert gc.get_freeze_count() > 0
    assert gc.get_freeze_count() == 0


def test_a_mode_the_served_guard_cannot_serve_fails_the_start_with_its_reason():
    # an abstaining Guard (no fallback_action) has nothing to execute once the alarm fires
    with pytest.raises(ConfigError, match="on_alarm='fallback' needs a Guard with a fallback"):
        create_app(Settings(on_alarm="fallback"))
    with pytest.raises(ConfigError, match="on_ood='fallback' needs"):
        create_app(Settings(on_ood="fallback"))
    assert create_app(Settings(on_alarm="fallback", fallback_action=0)).state.uaq.served
