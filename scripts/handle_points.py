# How many cloud points lie at the drawer handle in each demo's first frame (EXPERIMENTS.md, session 6).
# The handle centre is the hand position (world) at the first step whose gripper action closes.
# Usage: python scripts/handle_points.py FILE.hdf5... (needs numpy and h5py, e.g. the venv of
# scripts/robomimic_check.sh: .venv-robomimic/bin/python).
import sys, h5py, numpy as np
BASE = np.array([0.0, -0.2, 0.8])
for path in sys.argv[1:]:
    f = h5py.File(path, "r")
    rows = []
    for k in sorted(f["data"].keys(), key=lambda s: int(s.split("_")[1])):
        d = f["data"][k]
        a = d["actions"][:]
        eef = d["obs/robot0_eef_pos"][:]
        close = np.nonzero(a[:, -1] > 0)[0]
        if len(close) == 0:
            continue
        h = eef[close[0]] - BASE
        pc = d["obs/point_cloud"][0][:, :3]
        near = np.all(np.abs(pc - h) < np.array([0.06, 0.03, 0.03]), axis=1).sum()
        near10 = (np.linalg.norm(pc - h, axis=1) < 0.10).sum()
        rows.append((k, h.round(3), int(near), int(near10), len(np.unique(pc.round(4), axis=0))))
    print(path)
    for r in rows:
        print("  ", *r)
    print("   mean handle-box points", np.mean([r[2] for r in rows]), "within 10 cm", np.mean([r[3] for r in rows]))
