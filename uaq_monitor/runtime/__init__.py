"""The serving-side core: numpy (and, from the Guard on, onnxruntime) only. Imports no torch."""
