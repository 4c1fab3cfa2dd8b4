import pytest

pytest.importorskip("onnx")

from tiny_onnx import linear_model  # noqa: E402


@pytest.fixture
def model_path(tmp_path):
    return linear_model(tmp_path / "model.onnx")
