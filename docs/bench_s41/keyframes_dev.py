"""One graph solve of a survey with solve.graph.keyframe_every K (defaults otherwise, no
relinearised passes: bench_solve.solve), its poses and covariances written to ./dev_K.npz.

    PYTHONPATH=src python docs/bench_s41/keyframes_dev.py SURVEY K   (from the repository root)
"""
import sys, time, json
sys.path.insert(0, "tools")
from bench_solve import load_survey, load_solve_input, solve
from tunnelgraph.config import Config
import numpy as np
survey = load_survey(sys.argv[1])
data = load_solve_input(survey)
K = int(sys.argv[2])
cfg = Config().solve.graph.model_copy(update={"keyframe_every": K})
t0 = time.perf_counter()
sol, _, total = solve("graph", data, None, cfg, survey.fps)
print("K", K, "wall", round(time.perf_counter() - t0, 1), "frames", sol.frames.size, sol.info.get("keyframes"))
np.savez(f"./dev_{K}.npz", frames=sol.frames, poses=sol.poses, covs=sol.covariances)
