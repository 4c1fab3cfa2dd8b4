import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("gymnasium")
