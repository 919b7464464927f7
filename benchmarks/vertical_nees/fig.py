"""Per-state NEES over time, corridor, 20 runs x 60 s: old (5f59ec2) vs new filter."""
import sys, numpy as np, matplotlib; matplotlib.use("Agg"); import matplotlib.pyplot as plt
names = ["theta_r","omega_r","theta_s","omega_s","bias","d_0","h_0","s_0","d_1","h_1","s_1"]
fig, axs = plt.subplots(1, 2, figsize=(13, 4.5), sharey=True)
for ax, (tag, f) in zip(axs, [("before (5f59ec2)", sys.argv[1]), ("after (cell-crossing noise)", sys.argv[2])]):
    d = np.load(f); e, var, nees = d["e"], d["var"], d["nees"]
    t = np.arange(e.shape[1]) * 0.05
    k = 40  # 2 s moving mean
    sm = lambda a: np.convolve(a, np.ones(k) / k, mode="same")
    for j, nm in enumerate(names):
        ax.semilogy(t, sm(np.mean(e[:, :, j] ** 2 / var[:, :, j], 0)), lw=0.8, label=nm)
    ax.semilogy(t, sm(nees.mean(0) / e.shape[2]), "k", lw=2, label="ANEES / n")
    ax.axhline(1, color="k", ls="--", lw=0.6)
    ax.set_title(f"corridor, {e.shape[0]} runs: {tag}"); ax.set_xlabel("time (s)"); ax.grid(alpha=0.3, which="both")
axs[0].set_ylabel("mean normalised squared error (2 s moving mean)")
axs[1].legend(fontsize=7, ncol=2)
fig.tight_layout(); fig.savefig(sys.argv[3], dpi=80)
