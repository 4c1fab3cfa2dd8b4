"""The serving-side core: numpy and onnxruntime only (never torch): the Guard, calibration,
scoring, alarms and detection metrics."""
