"""A teacher written in Python (advice_client.teacher, its own policy and budget rule) used by
the Rust student beside Rust teachers: the protocol, not our server, is the contract."""

from __future__ import annotations

import json
import subprocess

from advice_client import Advice, AdviceError, StateError, Teacher, Teachers

from conftest import binary

DOMAIN = "combination-lock:n=10"


def export(tmp_path, domain=DOMAIN):
    out = tmp_path / f"{domain.replace(':', '_')}.json"
    subprocess.run([binary("experiment"), "export", "--domain", domain, "--out", str(out)], check=True,
                   capture_output=True, timeout=60)
    return out


def student(tmp_path, teachers, name, *flags):
    argv = [binary("student"), "run", "--domain", DOMAIN, "--student-id", "py-interop", "--out",
            str(tmp_path / name), "--quiet", "--iterations", "6", "--steps", "150", *flags]
    for t in teachers:
        argv += ["--teacher", t.url()]
    return subprocess.run(argv, capture_output=True, text=True, timeout=300)


def test_python_teacher_speaks_the_protocol(rust_teacher, python_teacher, tmp_path):
    rust = rust_teacher(DOMAIN)
    fp = Teacher(rust.addr, "x").fingerprint
    py = python_teacher(export(tmp_path), fp, budget=3)
    t = Teacher(py.addr, "s1")
    d = t.describe()
    assert (d.fingerprint, d.task, d.states, d.actions) == (fp, DOMAIN, 11, 2)
    assert d.policy.startswith("python-")
    # Its own budget rule: every query costs one, re-asks included.
    assert [t.advise(0).budget_left, t.advise(0).budget_left] == [2, 1]
    batch = t.advise_batch([1, 2])
    assert isinstance(batch[0], Advice) and isinstance(batch[1], StateError)
    assert batch[1].code == "RESOURCE_EXHAUSTED"
    try:
        t.advise(5)
        raise AssertionError("the budget is spent")
    except AdviceError as e:
        assert e.code == "RESOURCE_EXHAUSTED"
    assert (t.budget().spent, t.budget().left) == (3, 0)
    assert isinstance(list(Teacher(py.addr, "s2").stream([0, 99]))[1], StateError)
    try:
        Teacher(py.addr, "s3", fingerprint="0" * 32).advise(0)
        raise AssertionError("a wrong fingerprint is refused")
    except AdviceError as e:
        assert e.code == "FAILED_PRECONDITION"
    # Python and Rust teachers of one task vote together; the Python policy agrees ("a").
    assert Teachers([rust.addr, py.addr], "s4").vote(4) == 0


def test_python_teacher_ledger_survives_a_restart(rust_teacher, python_teacher, tmp_path):
    fp = Teacher(rust_teacher(DOMAIN).addr, "x").fingerprint
    task, ledger = export(tmp_path), tmp_path / "ledger.json"
    py = python_teacher(task, fp, budget=5, ledger=ledger)
    t = Teacher(py.addr, "s1")
    assert [t.advise(s).budget_left for s in (0, 1)] == [4, 3]
    assert py.terminate() == 0
    again = Teacher(python_teacher(task, fp, budget=5, ledger=ledger).addr, "s1")
    assert (again.budget().spent, again.advise(2).budget_left) == (2, 2)


def test_rust_student_uses_a_python_teacher_beside_rust_teachers(rust_teacher, python_teacher, tmp_path):
    rust = [rust_teacher(DOMAIN), rust_teacher(DOMAIN)]
    fp = Teacher(rust[0].addr, "x").fingerprint
    ledger = tmp_path / "py-ledger.json"
    py = python_teacher(export(tmp_path), fp, budget=4, ledger=ledger)
    # Every reply within the deadline votes (the Rust teachers answer first: with the default
    # early close the vote is decided before the Python teacher's reply arrives).
    run = student(tmp_path, [*rust, py], "run", "--no-early-close")
    assert run.returncode == 0, run.stderr
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["done"] and s["iteration"] == 6
    teachers = s["teachers"]
    assert [t["policy"] for t in teachers] == ["optimal", "optimal", "python-value-iteration:0.99"]
    assert all(t["verified"] for t in teachers)
    # Voting: the Python teacher's replies were counted while its budget lasted...
    assert s["votes"][2] > 0, s
    # ... and then it refused (RESOURCE_EXHAUSTED: 4 queries), while the Rust teachers went on.
    assert teachers[2]["exhausted"] > 0 and s["budget_spent"][2] == 4, teachers[2]
    assert all(t["exhausted"] == 0 and t["alive"] for t in teachers[:2]), teachers
    assert s["votes"][0] > s["votes"][2] and s["votes"][1] > s["votes"][2]
    # The Python teacher's own ledger agrees with what the student saw.
    assert json.loads(ledger.read_text()) == {"py-interop": 4}
    assert py.terminate() == 0


def test_rust_student_refuses_a_python_teacher_of_another_task(rust_teacher, python_teacher, tmp_path):
    rust = rust_teacher(DOMAIN)
    other_fp = Teacher(rust_teacher("combination-lock:n=5").addr, "x").fingerprint
    py = python_teacher(export(tmp_path), other_fp, budget=4)
    run = student(tmp_path, [rust, py], "refused")
    assert run.returncode == 1
    assert "fingerprint" in run.stderr and other_fp in run.stderr, run.stderr
