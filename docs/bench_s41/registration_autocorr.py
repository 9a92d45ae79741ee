"""Autocorrelation along each cycle of the registrations' errors against the truth (a
simulator diagnostic: the error of raw_qTp, Q <- P, as a tangent vector [rotation, translation]
in GTSAM's order), high-passed by subtracting its running mean over HALF frames either side
(the slow part is the range-dependent bias the calibration carries), and the integrated
autocorrelation time tau = 1 + 2 sum_k rho(k) up to the first lag where rho < 0.05 (at most
60): how many consecutive registrations count as one independent one.

    python docs/bench_s41/registration_autocorr.py SURVEY
"""

import sys

import numpy as np

from tunnelgraph import geometry as geo
from tunnelgraph.io.measurements import load_measurement_arrays
from tunnelgraph.io.survey import load_survey, load_truth

root = sys.argv[1]
t, s, a = load_truth(root), load_survey(root), load_measurement_arrays(root)
qTp, ok = a["raw_qTp"], a["raw_status"] == 0
e = geo.log_se3(geo.invert_pose(qTp) @ (geo.invert_pose(t.wTq) @ t.wTp))
names = ("rot x", "rot y", "rot z", "trans x", "trans y", "trans z")
lags = (1, 2, 3, 5, 10, 30)
HALF = 30
taus, acs, fast_sd, slow_sd = [], [], [], []
for c in s.cycles:
    f = np.arange(c.first_frame, c.last_frame + 1)
    f = f[ok[f]]
    kern = np.ones(2 * HALF + 1) / (2 * HALF + 1)
    slow = np.stack([np.convolve(e[f, j], kern, mode="same") for j in range(6)], axis=1)
    E = (e[f] - slow)[HALF:-HALF]
    fast_sd.append(E.std(axis=0))
    slow_sd.append((slow - slow.mean(axis=0))[HALF:-HALF].std(axis=0))
    E = E / E.std(axis=0)
    rho = np.array([[np.mean(E[:-k, j] * E[k:, j]) for k in range(1, 61)] for j in range(6)])
    tau = []
    for j in range(6):
        below = np.flatnonzero(rho[j] < 0.05)
        stop = below[0] if below.size else rho.shape[1]
        tau.append(1 + 2 * rho[j, :stop].sum())
    taus.append(tau)
    acs.append(rho[:, [k - 1 for k in lags]])
taus_a, acs_a = np.array(taus), np.array(acs)
print(f"{root}: {len(s.cycles)} cycles; error sd (usable frames): rotation mrad "
      f"{np.round(e[ok][:, :3].std(0) * 1e3, 2)}, translation mm {np.round(e[ok][:, 3:].std(0) * 1e3, 1)}")
print("| component | rho at lag " + " / ".join(map(str, lags)) + " (mean over cycles) | tau (cycles' range) | sd fast / slow (mrad, mm) |")
print("|---|---|---|---|")
fs, ss = np.mean(fast_sd, axis=0) * 1e3, np.mean(slow_sd, axis=0) * 1e3
for j, n in enumerate(names):
    r = " / ".join(f"{v:.2f}" for v in acs_a[:, j].mean(0))
    print(f"| {n} | {r} | {taus_a[:, j].mean():.1f} ({taus_a[:, j].min():.1f}-{taus_a[:, j].max():.1f}) | {fs[j]:.2f} / {ss[j]:.2f} |")
