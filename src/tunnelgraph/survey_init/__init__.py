"""`tunnelgraph survey init`: a survey folder from a surveyor's own recordings.

Stages: `signals` (per-frame laser counts and image motion, read from the frames), `segment`
(pure: cycles, sections and hand-offs from the two UAVs' motion), `files` (the rig and
boundaries files), `build` (the whole verb: checks, sync, pairing, clock offsets, segmentation,
the survey written atomically).
"""
