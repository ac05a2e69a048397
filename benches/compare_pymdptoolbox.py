#!/usr/bin/env python3
"""Side-by-side solve times in ONE run: our solver vs pymdptoolbox's RelativeValueIteration and vs
mdpsolver's modified policy iteration (average criterion), with each peer's policy checked.

All three solve the same exported JSON file. Ours and pymdptoolbox use the same stopping rule,
sp(V_{n+1} - V_n) < 1e-8, on the transformed problem P' = tau P + (1 - tau) I (tau = 0.9):
pymdptoolbox has no aperiodicity transform, so it is given the transformed matrices, which is
exactly the problem our solver iterates on (without it, periodic tasks such as Block Dude never
converge). mdpsolver gets the original sparse P with criterion "average", tolerance 1e-8 and
`parallel=False` (our solver is single-threaded below 2^20 transitions: every task here).
Actions that a state does not have (the combination lock's last state) are filled with a copy
of its first action, which changes neither the optimum nor the work per sweep much. File loading and model building are excluded on every
side; each time is the median of RUNS runs, and the whole measurement is repeated ROUNDS times
(min and median of the round medians are printed: the machine may be shared).

A peer's policy is "correct" when its gain from every state (iterating its transformed chain)
matches our optimal gain within 1e-6; the number of states where its action differs from ours
is printed too (ties make some differences harmless).

Usage: python3 -m venv .venv-bench && .venv-bench/bin/pip install pymdptoolbox mdpsolver scipy numpy
       cargo build --release && .venv-bench/bin/python benches/compare_pymdptoolbox.py [--rounds 3]
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import mdptoolbox.mdp
import mdpsolver

ROOT = Path(__file__).resolve().parent.parent
EXPERIMENT = ROOT / "target" / "release" / "experiment"
TASKS = ["combination-lock", "grid-world", "block-dude",
         "random-mdp:states=2000,actions=4,successors=5,seed=1"]
TAU, EPS, RUNS = 0.9, 1e-8, 5
# mdpsolver spends tens of seconds on Block Dude: fewer runs there.
SLOW_RUNS = 1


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
    full = {}
    for s in range(S):
        for a in range(A):
            row = rows.get((s, a))
            if row is None:  # unavailable action: copy the first available one
                first = min(b for (x, b) in rows if x == s)
                row = rows[(s, first)]
                R[s, a] = R[s, first]
            full[(s, a)] = row
    P = []
    for a in range(A):
        ii, jj, vv = [], [], []
        for s in range(S):
            for s2, p in full[(s, a)]:
                ii.append(s); jj.append(s2); vv.append(TAU * p)
            ii.append(s); jj.append(s); vv.append(1 - TAU)
        P.append(sp.csr_matrix((vv, (ii, jj)), shape=(S, S)))
    return S, A, P, R, full


def policy_gain(P, R, policy, iters=20000):
    """Gain per state of a deterministic policy on the transformed chain (v <- r + P' v)."""
    S = R.shape[0]
    rows = sp.vstack([P[policy[s]].getrow(s) for s in range(S)]).tocsr()
    r = R[np.arange(S), policy]
    v = np.zeros(S)
    for _ in range(iters):
        nv = r + rows @ v
        g = nv - v
        v = nv - nv.min()
        if g.max() - g.min() < 1e-12 and _ > 100:
            break
    return g


def measure(spec, tmp):
    path = Path(tmp) / "task.json"
    subprocess.run([EXPERIMENT, "export", "--domain", spec, "--out", path], check=True, capture_output=True)
    ours = json.loads(subprocess.run(
        [EXPERIMENT, "solve", "--mdp", path, "--epsilon", str(EPS), "--tau", str(TAU),
         "--timing", str(RUNS)], check=True, capture_output=True, text=True).stdout)
    S, A, P, R, full = load(path)
    out = {"ours": ours["solve_seconds"], "sweep_equivalents": ours.get("sweep_equivalents"),
           "gain": ours["gain"]}
    times = []
    for _ in range(RUNS):  # a fresh solver per run; its constructor's input checks are not timed
        rvi = mdptoolbox.mdp.RelativeValueIteration(P, R, epsilon=EPS, max_iter=10**7)
        t = time.perf_counter()
        rvi.run()
        times.append(time.perf_counter() - t)
    out["pymdp"] = statistics.median(times)
    out["pymdp_policy"] = list(rvi.policy)

    probs = [[[p for (_, p) in full[(s, a)]] for a in range(A)] for s in range(S)]
    cols = [[[s2 for (s2, _) in full[(s, a)]] for a in range(A)] for s in range(S)]
    times = []
    for _ in range(SLOW_RUNS if spec.startswith("block-dude") else RUNS):
        # A fresh model per run (a solved model would warm-start the next solve); building it is
        # not timed.
        model = mdpsolver.model()
        model.mdp(discount=0.99, rewards=R.tolist(), tranMatProbs=probs, tranMatColumns=cols)
        t = time.perf_counter()
        model.solve(algorithm="mpi", criterion="average", tolerance=EPS, parallel=False)
        times.append(time.perf_counter() - t)
    out["mdpsolver"] = statistics.median(times)
    out["mdpsolver_policy"] = list(model.getPolicy())
    out["ours_policy"] = ours["policy"]
    out["P"], out["R"] = P, R
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    print(f"# machine: {os.cpu_count()} CPUs, load average {os.getloadavg()} at start; "
          f"{args.rounds} rounds, median of {RUNS} runs each (mdpsolver on Block Dude: {SLOW_RUNS})")
    rows = {spec: [] for spec in TASKS}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for spec in TASKS:
                rows[spec].append(measure(spec, tmp))
                sys.stderr.write(f"round {r + 1} {spec} done\n")
    print(f"# load average at end {os.getloadavg()}")
    print(f"{'task':<22} {'ours ms':>9} {'sw-eq':>6} {'pymdp ms':>9} {'ratio min/med':>14} "
          f"{'mdpsolver ms':>13} {'ratio min/med':>14} {'pymdp ok':>8} {'mdpsolver ok (states differing)':>32}")
    for spec in TASKS:
        rs = rows[spec]
        last = rs[-1]
        gstar = last["gain"]
        verdict = {}
        for peer in ["pymdp", "mdpsolver"]:
            g = policy_gain(last["P"], last["R"], np.array(last[f"{peer}_policy"]))
            differ = sum(1 for a, b in zip(last[f"{peer}_policy"], last["ours_policy"]) if a != b)
            verdict[peer] = (bool(np.all(np.abs(g - gstar) < 1e-6)), differ, float(np.max(np.abs(g - gstar))))
        ratio = {peer: sorted(x[peer] / x["ours"] for x in rs) for peer in ["pymdp", "mdpsolver"]}
        ours_ms = statistics.median(x["ours"] for x in rs) * 1e3
        name = spec.split(":")[0] if not spec.startswith("random") else "random 2000x4x5"
        print(f"{name:<22} {ours_ms:>9.3f} {last['sweep_equivalents'] or float('nan'):>6.1f} "
              f"{statistics.median(x['pymdp'] for x in rs) * 1e3:>9.2f} "
              f"{ratio['pymdp'][0]:>6.0f}x/{statistics.median(ratio['pymdp']):>5.0f}x "
              f"{statistics.median(x['mdpsolver'] for x in rs) * 1e3:>13.2f} "
              f"{ratio['mdpsolver'][0]:>6.1f}x/{statistics.median(ratio['mdpsolver']):>5.1f}x "
              f"{str(verdict['pymdp'][0]):>8} {str(verdict['mdpsolver'][0]):>6} ({verdict['mdpsolver'][1]} differ, "
              f"max gain gap {verdict['mdpsolver'][2]:.2e})")
        sys.stdout.flush()


if __name__ == "__main__":
    main()
