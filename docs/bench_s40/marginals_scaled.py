import sys, time
sys.path.insert(0, "/work/scratch/s40/wt_new/tools")
import bench_solve as bs
import numpy as np
from tunnelgraph.backend.graph import solve as S
from tunnelgraph.backend.graph.variance import Columns
from tunnelgraph.config import Config
from tunnelgraph.io.survey import load_survey
from tunnelgraph.stages import load_solve_input
from tunnelgraph.backend.solve import solve
import gtsam
from gtsam.symbol_shorthand import X as Xk

def scaled(lin, d):
    out = gtsam.GaussianFactorGraph()
    unit = {}
    for i in range(lin.size()):
        f = gtsam.JacobianFactor(lin.at(i))
        keys = list(f.keys())
        A = f.getA(); bb = f.getb()
        blocks, c = [], 0
        for k in keys:
            n = d[k].size
            blocks.append(A[:, c:c + n] / d[k][None, :]); c += n
        m = A.shape[0]
        model = unit.setdefault(m, gtsam.noiseModel.Unit.Create(m))
        args = []
        for k, B in zip(keys, blocks):
            args += [k, B]
        out.push_back(gtsam.JacobianFactor(*args, bb, model))
    return out

def m(b, o, frames, points=None):
    t = time.perf_counter()
    lin = b.graph.linearize(o.result)
    np.save("/work/scratch/s40/frames10.npy", np.asarray(frames))
    print("saved", time.perf_counter() - t, flush=True)
    hd = {}
    zv = o.result.zeroVectors()
    dims = {k: zv.at(k).size for k in o.result.keys()}
    for i in range(lin.size()):
        f = gtsam.JacobianFactor(lin.at(i)); A = f.getA(); c = 0
        for k in f.keys():
            n = dims[k]
            hd[k] = hd.get(k, 0.0) + (A[:, c:c + n] ** 2).sum(axis=0); c += n
    k0 = Xk(100342)
    print("diag x100342", np.sqrt(hd[k0]), flush=True)
    keys = list(o.result.keys())
    d = {k: np.sqrt(np.maximum(hd[k], 1e-300)) for k in keys}
    allv = np.concatenate([d[k] for k in keys])
    print("sqrt diag range", allv.min(), allv.max(), flush=True)
    mx = max(len(lin.at(i).keys()) for i in range(lin.size()))
    print("max keys per factor", mx, flush=True)
    try:
        gtsam.Marginals(lin, o.result); print("unscaled linear Marginals OK ?!", flush=True)
    except RuntimeError as e:
        print("unscaled linear fails:", str(e).strip().splitlines()[1][:60], flush=True)
    sl = scaled(lin, d)
    print("scaled graph built", time.perf_counter() - t, flush=True)
    try:
        mq = gtsam.Marginals(sl, o.result)
        poses = []
        for i in frames:
            k = Xk(int(i)); D = np.diag(d[k]**-1)
            poses.append(D @ mq.marginalCovariance(k) @ D)
        sd = np.sqrt(np.array([np.diag(p) for p in poses]))
        print("SCALED OK", time.perf_counter() - t, "s; sections", len(frames), "sigma trans max", sd[:, 3:].max(), "rot max", sd[:, :3].max(), flush=True)
        np.save("/work/scratch/s40/marg10_scaled_sd.npy", sd)
    except RuntimeError as e:
        print("scaled fails too:", str(e).strip().splitlines()[:2], flush=True)
    raise RuntimeError("stop")

S.marginals = m
survey = load_survey("/work/main/runs/paper_model_tunnel/survey")
data = bs.tile_input(load_solve_input(survey), int(sys.argv[1]))
g = Config().solve.graph
g = g.model_copy(update={"noise": g.noise.model_copy(update={"self_check": False})})
sol, _, total = solve("graph", data, None, g, survey.fps)
