"""Deployment tests run the real tools: Debian's prometheus and promtool, kubernetes-validate.

Where a tool is missing they skip, unless UAQ_REQUIRE_DEPLOY_TOOLS=1 (set by .ci/run), where
a missing tool is a failure: CI must not go green without having run them.
"""

import os
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"


def require(tool: str) -> str:
    path = shutil.which(tool)
    if path is None:
        msg = f"{tool} is not installed (Debian: apt-get install prometheus)"
        if os.environ.get("UAQ_REQUIRE_DEPLOY_TOOLS") == "1":
            pytest.fail(msg)
        pytest.skip(msg)
    return path
