#!/usr/bin/env python3
"""Why the random sparse MDP cannot be solved in <= 10 sweep-equivalents by any method built
from products with the chain (partial evaluations, Anderson, GMRES, Chebyshev): the spectrum.

It exports `random-mdp:states=2000,actions=4,successors=5,seed=1`, solves it with our solver,
builds the optimal policy's chain P_pi densely and prints its eigenvalue moduli. A random sparse
chain's eigenvalues other than 1 fill a disk of radius r around 0 (the circular law; the
fractions printed below match a uniform disk). On such a spectrum no polynomial in P beats
plain iteration: the best residual after k products is r^k (for a disk of radius r around 1 in
the spectrum of I - P, min over q(0) = 1 of max |q| is r^k), so reaching sp(residual) < EPS
from a span of about 1 needs about log(EPS) / log(r) products with P_pi or with the full
operator. A full sweep costs 1 sweep-equivalent and a product with P_pi 1/|A| of it, and the
greedy policy must be settled (and then certified) by full sweeps: the floor printed is
f + (k - f) / |A| for f full sweeps.

Usage: python3 -m venv .venv-bench && .venv-bench/bin/pip install numpy
       cargo build --release && .venv-bench/bin/python benches/solver_spectrum.py
"""
import json
import subprocess
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
EXPERIMENT = ROOT / "target" / "release" / "experiment"
SPEC = "random-mdp:states=2000,actions=4,successors=5,seed=1"


def main():
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "mdp.json"
        subprocess.run([EXPERIMENT, "export", "--domain", SPEC, "-o", path], check=True)
        d = json.loads(path.read_text())
    solved = json.loads(subprocess.run([EXPERIMENT, "solve", "--domain", SPEC, "--epsilon", "1e-8"],
                                       check=True, capture_output=True, text=True).stdout)
    policy, n_states, n_actions = solved["policy"], d["states"], d["actions"]
    chain = np.zeros((n_states, n_states))
    for s, a, s2, p in (t[:4] for t in d["transitions"]):
        if policy[s] == a:
            chain[s, s2] += p
    eigenvalues = np.linalg.eigvals(chain)
    moduli = np.sort(np.abs(eigenvalues))[::-1]
    r = moduli[1]
    print(f"{SPEC}: optimal policy's chain, largest moduli {np.round(moduli[:4], 4).tolist()}")
    inner = moduli[1:]
    print(f"eigenvalues with |z| > 0.8 r: {np.mean(inner > 0.8 * r):.2f} (uniform disk: 0.36); "
          f"> 0.5 r: {np.mean(inner > 0.5 * r):.2f} (uniform disk: 0.75)")
    print(f"ours at epsilon 1e-8: {solved['sweeps']} full + {solved['evaluation_sweeps']} partial sweeps "
          f"= {solved['sweep_equivalents']} sweep-equivalents")
    for tau in (0.9, 1.0):
        # Under the aperiodicity transform tau P + (1 - tau) I.
        rt = np.sort(np.abs(tau * eigenvalues + (1 - tau)))[::-1][1]
        for eps in (1e-8, 1e-10):
            k = np.log(eps) / np.log(rt)
            floors = ", ".join(f"{f} full: {f + (k - f) / n_actions:.2f}" for f in (3, 4, 5))
            print(f"tau {tau}: r = {rt:.4f}; epsilon {eps:g}: >= {k:.1f} products; "
                  f"sweep-equivalent floor with {floors}")


if __name__ == "__main__":
    main()
