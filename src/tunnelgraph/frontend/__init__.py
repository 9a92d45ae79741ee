"""The front-end: from a survey's pixels (or camera frames) to the measurements every back-end
reads. Light-section triangulation (`lightsection.py`), 2D-3D registration
(`registration.py`), landmarks and the eq. 5-7 stabilisation (`landmarks.py`), travel
directions (`direction.py`), telemetry priors (`telemetry.py`), extraction from frames
(`laserline.py`, `media.py`, `sync.py`); `run.py` runs them over a survey."""
