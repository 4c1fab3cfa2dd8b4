import json

import pytest
from tiny_onnx import linear_model, metadata

from uaq_monitor.artifact import load_artifact
from uaq_monitor.errors import ArtifactError


def test_loads_metadata_and_hashes_the_file(model_path):
    a = load_artifact(model_path)
    assert a.metadata == metadata()
    assert a.obs_shape == (4,) and a.n_actions == 2 and a.score_output == "energy"
    import hashlib

    assert a.sha256 == hashlib.sha256(model_path.read_bytes()).hexdigest()


def test_corrupt_truncated_and_foreign_files_raise(tmp_path, model_path):
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"\x00\x01not a protobuf at all" * 10)
    with pytest.raises(ArtifactError, match="not a loadable ONNX model"):
        load_artifact(junk)
    data = model_path.read_bytes()
    cut = tmp_path / "cut.onnx"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(ArtifactError, match="not a loadable ONNX model"):
        load_artifact(cut)
    foreign = linear_model(tmp_path / "foreign.onnx", meta=False)
    with pytest.raises(ArtifactError, match="not a uaq-monitor model"):
        load_artifact(foreign)
    with pytest.raises(ArtifactError, match="no model at"):
        load_artifact(tmp_path / "missing.onnx")


def test_metadata_is_validated(tmp_path):
    old = linear_model(tmp_path / "old.onnx", meta=metadata(schema_version=99))
    with pytest.raises(ArtifactError, match="schema_version"):
        load_artifact(old)
    m = metadata()
    del m["score_output"]
    with pytest.raises(ArtifactError, match="lacks"):
        load_artifact(linear_model(tmp_path / "bad.onnx", meta=m))
    shape = metadata(observation={"shape": [5], "dtype": "float32"})
    with pytest.raises(ArtifactError, match="input shape"):
        load_artifact(linear_model(tmp_path / "shape.onnx", meta=shape))
    ens = metadata(score_output="ensemble_score")
    with pytest.raises(ArtifactError, match="lack"):
        load_artifact(linear_model(tmp_path / "ens.onnx", meta=ens))
    assert json.loads(json.dumps(metadata()))  # metadata is plain JSON
