import pytest
from deploy_env import require


@pytest.fixture
def promtool() -> str:
    return require("promtool")


@pytest.fixture
def prometheus() -> str:
    return require("prometheus")
