import os

# Deterministic, quiet runs on a 2-core machine.
os.environ.setdefault("PYTHONHASHSEED", "0")
