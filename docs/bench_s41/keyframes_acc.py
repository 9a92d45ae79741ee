"""Pose errors against the truth of every section of ./dev_K.npz (keyframes_dev.py), in the
tunnel-start frame (axial, lateral, vertical), and with two K the difference between them and
the median translational sigma.

    python docs/bench_s41/keyframes_acc.py SURVEY 10 1
"""
import sys, numpy as np
sys.path.insert(0, "src")
from tunnelgraph.io.survey import load_truth, load_survey
root = sys.argv[1]
t = load_truth(root); s = load_survey(root)
q1 = s.cycles[0].first_frame
from tunnelgraph.evaluation.metrics import start_frame_rotation
Rs = start_frame_rotation(t)
res = {}
for K in sys.argv[2:]:
    z = np.load(f"./dev_{K}.npz")
    est = np.einsum("ij,kjl->kil", t.wTq[q1], z["poses"])
    e = (est[:, :3, 3] - t.wTp[z["frames"], :3, 3]) @ Rs  # axial, lateral, vertical
    res[K] = (z["frames"], e, z["covs"])
    print(K, "pos err RMS mm axial/lat/vert", np.round(np.sqrt((e**2).mean(0)) * 1e3, 2))
if len(res) == 2:
    (f1, e1, c1), (f2, e2, c2) = res.values()
    assert (f1 == f2).all()
    d = e1 - e2
    print("diff RMS mm", np.round(np.sqrt((d**2).mean(0)) * 1e3, 3), "max", np.round(np.abs(d).max(0) * 1e3, 2))
    s1 = np.sqrt(np.einsum("kii->ki", c1)[:, 3:]); s2 = np.sqrt(np.einsum("kii->ki", c2)[:, 3:])
    print("sigma median mm (cam axes)", np.round(np.nanmedian(s1, 0) * 1e3, 2), np.round(np.nanmedian(s2, 0) * 1e3, 2))
