import sys, numpy as np
def tsd(a): return np.sqrt(np.trace(a[:, 3:, 3:], axis1=1, axis2=2))
for s in sys.argv[1:]:
    z = np.load(f"/work/scratch/s40/truth{s}.npz")
    t = tsd(z["true"])
    out = []
    for name in ("old", "new"):
        r = np.abs(tsd(z[name]) / t - 1)
        out.append(f"{name}: median |d| {np.median(r):.4f} max |d| {r.max():.4f}")
    print(f"seed {s}: sections {t.size}, re-solved propagated sigma median {1e3*np.median(t):.1f} mm; " + "; ".join(out))
