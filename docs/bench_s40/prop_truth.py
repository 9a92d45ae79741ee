"""Old (per-direction relinearised GN step), new (first order, one factorisation) and the
re-solved sensitivity of the paper survey's second stage along every direction."""
import importlib.util, sys, time
import numpy as np
import gtsam
from gtsam.symbol_shorthand import X as Xk
from tunnelgraph.backend.graph import propagate
from tunnelgraph.backend.graph.solve import calibrated_input, run_stage
from tunnelgraph.config import load_config
from tunnelgraph.stages import load_inputs, solve_survey
from pathlib import Path

spec = importlib.util.spec_from_file_location("tunnelgraph.backend.graph.propagate_old", "/work/scratch/s40/propagate_old.py")
old = importlib.util.module_from_spec(spec); sys.modules[spec.name] = old; spec.loader.exec_module(old)
survey, dest = sys.argv[1], sys.argv[2]
orig = propagate.propagated_covariances

def tsd(add):
    return np.sqrt(np.trace(add[:, 3:, 3:], axis1=1, axis2=2))

def wrap(data, cal, cal_cov, cfg, b, o, frames):
    t = time.perf_counter(); new = orig(data, cal, cal_cov, cfg, b, o, frames); tn = time.perf_counter() - t
    t = time.perf_counter(); add_old = old.propagated_covariances(data, cal, cal_cov, cfg, b, o, frames); to = time.perf_counter() - t
    x_hat = o.result
    focal = cal_cov.shape[0] > 11 + len(cal.odometry_scale)
    mv = old._Mover(b, data, cal, cfg, x_hat, focal)
    step0 = mv.linear(cal).optimize(mv.ordering)
    m0 = x_hat.retract(step0)
    D0 = np.stack([x_hat.atPose3(Xk(int(i))).localCoordinates(m0.atPose3(Xk(int(i)))) for i in frames])
    print("old path's step at zero perturbation: translation norm max/median mm", 1e3*np.linalg.norm(D0[:, 3:], axis=1).max(), 1e3*np.median(np.linalg.norm(D0[:, 3:], axis=1)), flush=True)
    w, U = np.linalg.eigh(0.5 * (cal_cov + cal_cov.T))
    tight = {"relative_tolerance": 1e-12, "max_iterations": 60, "marginals": "none"}
    def resolve(c):
        d2, s2 = calibrated_input(data, c, cfg)
        s2 = s2.model_copy(update={**tight, "noise": s2.noise.model_copy(update={"self_check": False, "estimate": False})})
        sol, _, _ = run_stage(d2, s2, 30.0)
        return dict(zip(sol.frames.tolist(), sol.poses))
    base = resolve(cal)
    true = np.zeros_like(new)
    for j in np.flatnonzero(w > 0):
        mv_j = resolve(propagate.perturbed(cal, np.sqrt(w[j]) * U[:, j]))
        D = np.stack([gtsam.Pose3(base[int(i)]).localCoordinates(gtsam.Pose3(mv_j[int(i)])) for i in frames])
        true += D[:, :, None] * D[:, None, :]
        print("direction", j, flush=True)
    s_true, s_old, s_new = tsd(true), tsd(add_old), tsd(new)
    for name, s in (("old", s_old), ("new", s_new)):
        r = s / s_true - 1
        print(f"{name}: propagated sigma vs re-solved: rel diff median {np.median(r):+.4f} min {r.min():+.4f} max {r.max():+.4f}", flush=True)
    print("seconds new", tn, "old", to, flush=True)
    np.savez(dest, true=true, old=add_old, new=new, D0=D0, frames=frames)
    return new

propagate.propagated_covariances = wrap
cfg = load_config(Path(propagate.__file__).parents[4] / "configs/sim/paper_model_tunnel.yaml")
cfg = cfg.model_copy(update={"solve": cfg.solve.model_copy(update={"output": cfg.solve.output.model_copy(update={"cloud": False})})})
solve_survey(cfg, load_inputs(survey), "graph", dest + ".work")
