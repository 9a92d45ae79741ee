"""The simulator: the tunnel world, both UAVs' motion, sensor-level measurements and
telemetry (`simulate.py`), and the cameras' rendered frames (`render.py`, `media.py`). It
models sensors, not answers: every estimation error downstream comes from the real estimators
run on its noisy sensor data."""
