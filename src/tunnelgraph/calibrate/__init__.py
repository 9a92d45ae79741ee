"""Calibration of the survey's sensors from the user's own recordings (issue 18): camera
intrinsics from board views (`intrinsics`), the boards and their detection (`boards`)."""
