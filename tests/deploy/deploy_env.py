"""Deployment tests run the real tools: Debian's prometheus and promtool, kubernetes-validate.

Where a tool is missing they skip, unless UAQ_REQUIRE_DEPLOY_TOOLS=1 (set by .ci/run), where
a missing tool is a failure: CI must not go green without having run them.
"""

import os
import shutil
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"


def require(tool: str) -> str:
    """The tool's path: this virtualenv's bin first (pip-installed tools), then PATH."""
    path = shutil.which(tool, path=os.path.dirname(sys.executable)) or shutil.which(tool)
    if path is None:
        msg = f"{tool} is not installed (Debian: apt-get install prometheus)"
        if os.environ.get("UAQ_REQUIRE_DEPLOY_TOOLS") == "1":
            pytest.fail(msg)
        pytest.skip(msg)
    return path
