"""Run the graph solve on a survey, saving the propagated covariance, the total covariances,
the poses and the checkpoint NEES (whichever tunnelgraph PYTHONPATH points at)."""
import json, sys, time
from pathlib import Path
import numpy as np
from tunnelgraph.backend.graph import propagate
from tunnelgraph.config import load_config
from tunnelgraph.stages import load_inputs, solve_survey

survey, dest, work = sys.argv[1], sys.argv[2], sys.argv[3]
orig = propagate.propagated_covariances
saved = {}
def wrap(*a, **k):
    t = time.perf_counter()
    out = orig(*a, **k)
    saved["add"] = out
    saved["seconds"] = time.perf_counter() - t
    return out
propagate.propagated_covariances = wrap
cfg = load_config(Path(propagate.__file__).parents[4] / "configs/sim/paper_model_tunnel.yaml")
cfg = cfg.model_copy(update={"solve": cfg.solve.model_copy(update={"output": cfg.solve.output.model_copy(update={"cloud": False})})})
r = solve_survey(cfg, load_inputs(survey), "graph", work)
m = json.loads((Path(work) / "metrics.json").read_text())
z = np.load(Path(work) / "poses.npz")
np.savez(dest, add=saved["add"], cov=z["covariances"], poses=z["poses"], nees=m["nees"]["mean"],
         seconds=saved["seconds"], solve=m["solve_seconds"])
print(survey, "nees", m["nees"]["mean"], "prop s", saved["seconds"], "solve s", m["solve_seconds"])
