#!/usr/bin/env python3
"""Summaries of `experiment run` CSVs for results/learners (issue 11): final regret (mean ± s.e.
over trials), last-10% average reward, and the average reward of every 100k-step window (mean over
trials; its minimum). Usage: scripts/learners_summary.py [--window N] file.csv ..."""
import csv, math, sys
from collections import defaultdict

def mean_se(xs):
    n = len(xs)
    m = sum(xs) / n
    if n < 2:
        return m, 0.0
    v = sum((x - m) ** 2 for x in xs) / (n - 1)
    return m, math.sqrt(v / n)

def summarise(path, window):
    trials = defaultdict(list)
    with open(path) as f:
        for r in csv.DictReader(f):
            trials[int(r["trial"])].append(r)
    regret, tail, windows = [], [], defaultdict(list)
    for rows in trials.values():
        rows.sort(key=lambda r: int(r["iteration"]))
        regret.append(float(rows[-1]["cumulative_regret"]))
        steps = [int(r["steps"]) for r in rows]
        rew = [float(r["total_reward"]) for r in rows]
        k = max(1, math.ceil(len(rows) / 10))
        tail.append(sum(rew[-k:]) / sum(steps[-k:]))
        acc_s = acc_r = 0
        w = 0
        for s, x in zip(steps, rew):
            acc_s += s
            acc_r += x
            if acc_s >= window:
                windows[w].append(acc_r / acc_s)
                w += 1
                acc_s = acc_r = 0
    r0 = trials[min(trials)]
    label = f"{r0[0]['domain']} {r0[0]['method']} {r0[0]['teachers']} {r0[0]['learner']}"
    steps = sum(int(r["steps"]) for r in r0)
    (rm, rs), (tm, ts) = mean_se(regret), mean_se(tail)
    wm = [sum(v) / len(v) for _, v in sorted(windows.items())]
    out = f"{path}: {label}, {len(trials)} trials, {steps} steps: regret {rm:.1f} ± {rs:.1f}; last 10% {tm:.5f} ± {ts:.5f}"
    if wm:
        out += f"; {window}-step windows min {min(wm):.4f} (window {wm.index(min(wm)) + 1}), " + " ".join(f"{x:.4f}" for x in wm)
    return out

if __name__ == "__main__":
    args = sys.argv[1:]
    window = 100_000
    if args and args[0] == "--window":
        window = int(args[1])
        args = args[2:]
    for p in args:
        print(summarise(p, window))
