"""A teacher written in Python: serves ``advice.v1.Teacher`` from the proto alone.

It is not a wrapper of the Rust teacher: it reads a task in the project's JSON MDP format
(``experiment export --domain SPEC --out task.json``), computes its own policy by discounted
value iteration, and has its own budget rule: **every query costs one unit**, re-asks included
(the Rust teacher charges a (student, state) pair once). Spent budgets are kept in a JSON
ledger file, rewritten atomically after every charge, so they survive a restart.

    python -m advice_client.teacher --mdp task.json --fingerprint FP --budget 50 \\
        --ledger ledger.json --listen 127.0.0.1:0

The task fingerprint is given (``teacher describe`` or ``experiment`` print it): the student
compares it with its own, and every query must carry it. Prints ``listening on HOST:PORT`` on
stdout once it serves; SIGTERM or SIGINT stop it (streams end with UNAVAILABLE).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
from concurrent import futures

import grpc

from . import advice_pb2 as pb
from . import advice_pb2_grpc as pb_grpc

MAX_BATCH = 16384


def load_mdp(path: str):
    with open(path) as f:
        m = json.load(f)
    n, k = int(m["states"]), int(m["actions"])
    trans = {}  # (s, a) -> [(s2, p, r or None)]
    for t in m["transitions"]:
        s, a, s2, p = int(t[0]), int(t[1]), int(t[2]), float(t[3])
        r = float(t[4]) if len(t) == 5 else None
        trans.setdefault((s, a), []).append((s2, p, r))
    rewards = {(int(s), int(a)): float(r) for s, a, r in m.get("rewards", [])}
    names = m.get("action_names") or [str(a) for a in range(k)]
    return m.get("name", os.path.basename(path)), n, k, trans, rewards, names


def value_iteration(n, k, trans, rewards, gamma=0.99, sweeps=10000, tol=1e-10):
    """A greedy policy of the discounted values (ties: the lowest action id)."""

    def q(s, a, v):
        succ = trans[(s, a)]
        if (s, a) in rewards:
            r = rewards[(s, a)]
        else:
            r = sum(p * (rr or 0.0) for _, p, rr in succ)
        return r + gamma * sum(p * v[s2] for s2, p, _ in succ)

    v = [0.0] * n
    for _ in range(sweeps):
        delta = 0.0
        for s in range(n):
            acts = [a for a in range(k) if (s, a) in trans]
            best = max(q(s, a, v) for a in acts) if acts else 0.0
            delta = max(delta, abs(best - v[s]))
            v[s] = best
        if delta < tol:
            break
    policy = []
    for s in range(n):
        acts = [a for a in range(k) if (s, a) in trans]
        policy.append(max(acts, key=lambda a: (q(s, a, v), -a)) if acts else 0)
    return policy


class Ledger:
    """Units spent per student, in a JSON file rewritten atomically (temp file, fsync, rename)."""

    def __init__(self, path: str, budget: int):
        self.path, self.budget = path, budget
        self.lock = threading.Lock()
        self.spent = {}
        if os.path.exists(path):
            with open(path) as f:
                self.spent = {k: int(v) for k, v in json.load(f).items()}

    def _save(self):
        tmp = self.path + ".tmp"
        with open(tmp, "w") as f:
            json.dump(self.spent, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)

    def charge(self, student: str):
        """Spend one unit; returns the units left, or None when the budget is spent."""
        with self.lock:
            used = self.spent.get(student, 0)
            if used >= self.budget:
                return None
            self.spent[student] = used + 1
            self._save()
            return self.budget - used - 1

    def of(self, student: str) -> int:
        with self.lock:
            return self.spent.get(student, 0)


class Fault(Exception):
    def __init__(self, code: grpc.StatusCode, message: str):
        super().__init__(message)
        self.code, self.message = code, message


class PythonTeacher(pb_grpc.TeacherServicer):
    def __init__(self, task, n, k, names, policy, fingerprint, ledger: Ledger):
        self.task, self.n, self.k, self.names = task, n, k, names
        self.policy, self.fp, self.ledger = policy, fingerprint, ledger
        self.stopping = threading.Event()

    # Request-level checks, in the Rust teacher's order: student id, fingerprint.
    def _check(self, student: str, fingerprint: str):
        if not student or len(student) > 256 or any(ord(c) < 32 for c in student):
            raise Fault(grpc.StatusCode.INVALID_ARGUMENT, "student_id must be 1-256 printable characters")
        if not fingerprint:
            raise Fault(grpc.StatusCode.INVALID_ARGUMENT, "fingerprint is empty")
        if fingerprint != self.fp:
            raise Fault(
                grpc.StatusCode.FAILED_PRECONDITION,
                f"fingerprint {fingerprint} is not this teacher's task {self.task} ({self.fp})",
            )

    def _one(self, student: str, state: int) -> pb.AdviseResponse:
        if state >= self.n:
            raise Fault(grpc.StatusCode.INVALID_ARGUMENT, f"state {state} is not in 0..{self.n}")
        left = self.ledger.charge(student)
        if left is None:
            raise Fault(
                grpc.StatusCode.RESOURCE_EXHAUSTED,
                f"budget exhausted: student {student!r} has spent {self.ledger.budget} "
                f"of a budget of {self.ledger.budget} queries (every query costs one)",
            )
        return pb.AdviseResponse(state=state, action=self.policy[state], budget_left=left, charged=True)

    def _result(self, student: str, state: int) -> pb.AdviseResult:
        try:
            return pb.AdviseResult(advice=self._one(student, state))
        except Fault as f:
            return pb.AdviseResult(error=pb.AdviseError(code=f.code.value[0], message=f.message, state=state))

    def _guard(self, context):
        if self.stopping.is_set():
            context.abort(grpc.StatusCode.UNAVAILABLE, "the teacher is shutting down")

    def Describe(self, request, context):
        return pb.DescribeResponse(
            fingerprint=self.fp,
            task=self.task,
            states=self.n,
            actions=self.k,
            policy="python-value-iteration:0.99",
            default_budget=self.ledger.budget,
            action_names=self.names,
            tokens_required=False,
        )

    def Advise(self, request, context):
        self._guard(context)
        try:
            self._check(request.student_id, request.fingerprint)
            return self._one(request.student_id, request.state)
        except Fault as f:
            context.abort(f.code, f.message)

    def AdviseBatch(self, request, context):
        self._guard(context)
        try:
            self._check(request.student_id, request.fingerprint)
            if len(request.states) > MAX_BATCH:
                raise Fault(grpc.StatusCode.INVALID_ARGUMENT, f"at most {MAX_BATCH} states in a batch")
        except Fault as f:
            context.abort(f.code, f.message)
        results = [self._result(request.student_id, s) for s in request.states]
        charged = sum(1 for r in results if r.WhichOneof("result") == "advice")
        left = self.ledger.budget - self.ledger.of(request.student_id)
        return pb.AdviseBatchResponse(results=results, budget_left=max(left, 0), charged=charged)

    def AdviseStream(self, request_iterator, context):
        self._guard(context)
        for r in request_iterator:
            if self.stopping.is_set():
                context.abort(grpc.StatusCode.UNAVAILABLE, "the teacher is shutting down")
            try:
                self._check(r.student_id, r.fingerprint)
                yield pb.AdviseResult(advice=self._one(r.student_id, r.state))
            except Fault as f:
                yield pb.AdviseResult(error=pb.AdviseError(code=f.code.value[0], message=f.message, state=r.state))

    def Budget(self, request, context):
        self._guard(context)
        if not request.student_id:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "student_id is empty")
        spent = self.ledger.of(request.student_id)
        b = self.ledger.budget
        return pb.BudgetResponse(student_id=request.student_id, spent=spent, left=max(b - spent, 0), total=b)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m advice_client.teacher", description=__doc__.split("\n")[0])
    ap.add_argument("--mdp", required=True, help="the task, a JSON MDP file (experiment export)")
    ap.add_argument("--fingerprint", required=True, help="the task fingerprint students must send")
    ap.add_argument("--budget", type=int, required=True, help="queries per student (every query costs one)")
    ap.add_argument("--ledger", required=True, help="JSON file of spent budgets (created if missing)")
    ap.add_argument("--listen", default="127.0.0.1:0")
    ap.add_argument("--gamma", type=float, default=0.99)
    args = ap.parse_args(argv)

    task, n, k, trans, rewards, names = load_mdp(args.mdp)
    policy = value_iteration(n, k, trans, rewards, gamma=args.gamma)
    servicer = PythonTeacher(task, n, k, names, policy, args.fingerprint, Ledger(args.ledger, args.budget))
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=8))
    pb_grpc.add_TeacherServicer_to_server(servicer, server)
    port = server.add_insecure_port(args.listen)
    if port == 0:
        print(f"error: cannot listen on {args.listen}", file=sys.stderr)
        return 1
    server.start()
    host = args.listen.rsplit(":", 1)[0]
    print(f"listening on {host}:{port}", flush=True)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    stop.wait()
    servicer.stopping.set()
    server.stop(grace=5).wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
