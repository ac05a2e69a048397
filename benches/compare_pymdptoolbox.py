#!/usr/bin/env python3
"""Side-by-side solve times: our solver vs pymdptoolbox's RelativeValueIteration.

Both solve the same exported JSON file to the same stopping rule, sp(V_{n+1} - V_n) < 1e-8.
pymdptoolbox has no aperiodicity transform, so it is given the transformed matrices
P' = tau P + (1 - tau) I (tau = 0.9), which is exactly the problem our solver iterates on
(without it, periodic tasks such as Block Dude never converge). Actions that a state does not
have (the combination lock's last state) are filled with a copy of its first action, which
changes neither the optimum nor the work per sweep much. File loading is excluded on both
sides; each time is the median of several runs.

Usage: pip install pymdptoolbox scipy numpy
       cargo build --release && python3 benches/compare_pymdptoolbox.py
"""
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import mdptoolbox.mdp

ROOT = Path(__file__).resolve().parent.parent
EXPERIMENT = ROOT / "target" / "release" / "experiment"
TASKS = ["combination-lock", "grid-world", "block-dude",
         "random-mdp:states=2000,actions=4,successors=5,seed=1"]
TAU, EPS, RUNS = 0.9, 1e-8, 5


def load(path):
    d = json.loads(Path(path).read_text())
    S, A = d["states"], d["actions"]
    rows = {}
    for t in d["transitions"]:
        s, a, s2, p = t[0], t[1], t[2], t[3]
        rows.setdefault((s, a), []).append((s2, p))
    R = np.zeros((S, A))
    for s, a, r in d["rewards"]:
        R[s, a] = r
    P = []
    for a in range(A):
        ii, jj, vv = [], [], []
        for s in range(S):
            row = rows.get((s, a))
            if row is None:  # unavailable action: copy the first available one
                first = min(b for (x, b) in rows if x == s)
                row = rows[(s, first)]
                R[s, a] = R[s, first]
            for s2, p in row:
                ii.append(s); jj.append(s2); vv.append(TAU * p)
            ii.append(s); jj.append(s); vv.append(1 - TAU)
        P.append(sp.csr_matrix((vv, (ii, jj)), shape=(S, S)))
    return P, R


def main():
    print(f"{'task':<55} {'ours (ms)':>10} {'pymdptoolbox (ms)':>18} {'ratio':>7} {'gain ours':>12} {'gain pymdp':>12}")
    with tempfile.TemporaryDirectory() as tmp:
        for spec in TASKS:
            path = Path(tmp) / "task.json"
            subprocess.run([EXPERIMENT, "export", "--domain", spec, "--out", path], check=True)
            ours = json.loads(subprocess.run(
                [EXPERIMENT, "solve", "--mdp", path, "--epsilon", str(EPS), "--tau", str(TAU),
                 "--timing", str(RUNS)], check=True, capture_output=True, text=True).stdout)
            P, R = load(path)
            times, gain = [], None
            for _ in range(RUNS):
                rvi = mdptoolbox.mdp.RelativeValueIteration(P, R, epsilon=EPS, max_iter=10**7)
                t = time.perf_counter()
                rvi.run()
                times.append(time.perf_counter() - t)
                gain = rvi.average_reward
            theirs = statistics.median(times)
            print(f"{spec:<55} {ours['solve_seconds']*1e3:>10.3f} {theirs*1e3:>18.3f} "
                  f"{theirs/ours['solve_seconds']:>6.0f}x {ours['gain']:>12.8f} {gain:>12.8f}")
            sys.stdout.flush()


if __name__ == "__main__":
    main()
