#!/bin/sh
# The serving install: a virtualenv with the uaq-monitor wheel and its `serve` extra only (no
# torch, no gymnasium). Shared by the Dockerfile and tests/deploy/test_image.py.
#   sh deploy/docker/install-serve.sh VENV WHEEL_DIR
set -eu
venv="$1"
wheel="$(ls "$2"/uaq_monitor-*.whl)"
python3 -m venv "$venv"
"$venv/bin/pip" install --no-cache-dir --disable-pip-version-check "${wheel}[serve]"
