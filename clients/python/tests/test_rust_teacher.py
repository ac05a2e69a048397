"""The Python client (generated from proto/advice/v1/advice.proto) against real Rust teachers:
every RPC of advice.v1.Teacher, AdviseStream included, and every error code docs/teacher.md
documents."""

from __future__ import annotations

import queue
import re
import signal
import subprocess
import sys
from pathlib import Path

import grpc
import pytest

from advice_client import Advice, AdviceError, StateError, Teacher, Teachers
from advice_client import advice_pb2 as pb
from advice_client import advice_pb2_grpc as pb_grpc

N = 10  # combination-lock:n=10 has 11 states, 2 actions ("a" moves on, "b" resets)


def test_describe(rust_teacher):
    t = Teacher(rust_teacher().addr, "s1")
    d = t.describe()
    assert d.task == "combination-lock:n=10"
    assert re.fullmatch(r"[0-9a-f]{32}", d.fingerprint)
    assert (d.states, d.actions) == (N + 1, 2)
    assert list(d.action_names) == ["a", "b"]
    assert d.policy == "optimal" and d.default_budget == N + 1 and not d.tokens_required


def test_advise_charges_once_and_budget(rust_teacher):
    t = Teacher(rust_teacher().addr, "s1")
    first = t.advise(3)
    assert first == Advice(state=3, action=0, budget_left=N, charged=True)
    again = t.advise(3)
    assert again == Advice(state=3, action=0, budget_left=N, charged=False)
    b = t.budget()
    assert (b.student_id, b.spent, b.left, b.total) == ("s1", 1, N, N + 1)
    # Another student has its own budget.
    assert Teacher(t.addr, "s2").budget().spent == 0


def test_advise_batch_per_state_results(rust_teacher):
    t = Teacher(rust_teacher().addr, "s1")
    r = t.advise_batch([0, 1, 99, 1])
    assert [type(x) for x in r] == [Advice, Advice, StateError, Advice]
    assert r[0].charged and r[1].charged and not r[3].charged
    assert r[2].state == 99 and r[2].code == "INVALID_ARGUMENT"
    assert t.budget().spent == 2


def test_advise_stream_pipelined_in_order(rust_teacher):
    t = Teacher(rust_teacher().addr, "s1")
    states = list(range(N + 1)) + [42] + list(range(N + 1))
    results = list(t.stream(states))
    assert [r.state for r in results] == states
    assert all(isinstance(r, Advice) and r.charged for r in results[: N + 1])
    assert isinstance(results[N + 1], StateError) and results[N + 1].code == "INVALID_ARGUMENT"
    assert all(isinstance(r, Advice) and not r.charged for r in results[N + 2:])
    # The optimal policy of the lock is "a" everywhere.
    assert {r.action for r in results if isinstance(r, Advice)} == {0}
    assert t.budget().left == 0


def code(fn) -> str:
    with pytest.raises(AdviceError) as e:
        fn()
    return e.value.code


def test_invalid_argument(rust_teacher):
    addr = rust_teacher("combination-lock:n=10", "--max-batch", "4").addr
    t = Teacher(addr, "s1")
    assert code(lambda: t.advise(N + 1)) == "INVALID_ARGUMENT"  # unknown state
    assert code(lambda: Teacher(addr, "").advise(0)) == "INVALID_ARGUMENT"  # empty student id
    assert code(lambda: Teacher(addr, "bad\nid").advise(0)) == "INVALID_ARGUMENT"  # control character
    assert code(lambda: Teacher(addr, "x" * 257).advise(0)) == "INVALID_ARGUMENT"  # over 256 bytes
    assert Teacher(addr, "x" * 256).advise(0).charged  # 256 is allowed
    assert code(lambda: Teacher(addr, "s1", fingerprint="").advise(0)) == "INVALID_ARGUMENT"
    assert code(lambda: t.advise_batch([0, 1, 2, 3, 4])) == "INVALID_ARGUMENT"  # over --max-batch
    assert t.budget().spent == 0


def test_failed_precondition_wrong_fingerprint(rust_teacher):
    other = Teacher(rust_teacher("combination-lock:n=5").addr, "s1").fingerprint
    t = Teacher(rust_teacher().addr, "s1", fingerprint=other)
    assert code(lambda: t.advise(0)) == "FAILED_PRECONDITION"
    assert code(lambda: t.advise_batch([0])) == "FAILED_PRECONDITION"
    # Teachers of different tasks are not one group.
    with pytest.raises(ValueError):
        Teachers([rust_teacher().addr, rust_teacher("combination-lock:n=5").addr], "s1")


def test_resource_exhausted(rust_teacher):
    t = Teacher(rust_teacher("combination-lock:n=10", "--budget", "3").addr, "s1")
    for s in range(3):
        assert t.advise(s).charged
    with pytest.raises(AdviceError) as e:
        t.advise(3)
    assert e.value.code == "RESOURCE_EXHAUSTED"
    assert "spent 3 of a budget of 3" in e.value.message
    assert t.advise(2).charged is False  # re-asks stay free
    batch = t.advise_batch([0, 4])
    assert isinstance(batch[0], Advice) and batch[1].code == "RESOURCE_EXHAUSTED"
    assert [getattr(r, "code", None) for r in t.stream([5, 1])] == ["RESOURCE_EXHAUSTED", None]


def test_tokens_unauthenticated_and_permission_denied(rust_teacher, tmp_path):
    tokens = tmp_path / "tokens.toml"
    tokens.write_text('[tokens]\n"token-of-s1-0123456789" = "s1"\n"token-of-s2-0123456789" = "s2"\n')
    addr = rust_teacher("combination-lock:n=10", "--tokens", str(tokens)).addr
    # Every Teacher call needs a token, Describe too.
    assert code(lambda: Teacher(addr).describe()) == "UNAUTHENTICATED"
    d = Teacher(addr, token="token-of-s1-0123456789").describe()
    assert d.tokens_required
    fp = d.fingerprint
    assert code(lambda: Teacher(addr, "s1", fingerprint=fp).advise(0)) == "UNAUTHENTICATED"
    assert code(lambda: Teacher(addr, "s1", token="not-a-token", fingerprint=fp).advise(0)) == "UNAUTHENTICATED"
    s1 = Teacher(addr, "", token="token-of-s1-0123456789", fingerprint=fp)
    assert s1.advise(0).charged  # the student id comes from the token
    assert s1.budget().student_id == "s1"
    pretender = Teacher(addr, "s2", token="token-of-s1-0123456789", fingerprint=fp)
    assert code(lambda: pretender.advise(1)) == "PERMISSION_DENIED"
    assert code(pretender.budget) == "PERMISSION_DENIED"
    assert code(lambda: pretender.advise_batch([1])) == "PERMISSION_DENIED"
    try:
        streamed = [getattr(r, "code", "ok") for r in pretender.stream([1])]
    except AdviceError as e:
        streamed = [e.code]
    assert streamed == ["PERMISSION_DENIED"]
    assert Teacher(addr, "s2", token="token-of-s2-0123456789", fingerprint=fp).budget().spent == 0
    assert s1.budget().spent == 1


def test_out_of_range_message_too_large(rust_teacher):
    t = Teacher(rust_teacher("combination-lock:n=10", "--max-message-bytes", "1024").addr, "s1")
    assert t.advise(0).charged
    # 1000 states of 1-2 bytes each: more than 1024 bytes on the wire.
    assert code(lambda: t.advise_batch([1] * 1000)) == "OUT_OF_RANGE"


def test_unavailable_when_the_teacher_shuts_down(rust_teacher):
    teacher = rust_teacher()
    t = Teacher(teacher.addr, "s1")
    fp = t.fingerprint
    channel = grpc.insecure_channel(teacher.addr)
    stub = pb_grpc.TeacherStub(channel)
    q: "queue.Queue" = queue.Queue()

    def requests():
        while True:
            item = q.get()
            if item is None:
                return
            yield item

    responses = stub.AdviseStream(requests(), timeout=30)
    q.put(pb.AdviseRequest(student_id="s1", fingerprint=fp, state=1))
    first = next(responses)
    assert first.advice.charged
    # SIGTERM: the open stream ends with UNAVAILABLE, and the process exits 0.
    teacher.p.send_signal(signal.SIGTERM)
    with pytest.raises(grpc.RpcError) as e:
        for _ in responses:
            pass
    assert e.value.code() == grpc.StatusCode.UNAVAILABLE
    q.put(None)
    assert teacher.p.wait(timeout=30) == 0
    channel.close()


def test_readme_example_asks_teachers_in_three_lines(rust_teacher):
    """The README's three lines, run as they are against two real teachers."""
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    block = re.search(r"```python\n(.*?)```", readme, re.S).group(1)
    a, b = rust_teacher(), rust_teacher()
    code_text = block.replace("127.0.0.1:50051", a.addr).replace("127.0.0.1:50052", b.addr)
    assert len([l for l in code_text.splitlines() if l.strip()]) == 3
    out = subprocess.run(
        [sys.executable, "-c", code_text], capture_output=True, text=True, timeout=60,
        env={"PYTHONPATH": str(Path(__file__).resolve().parents[1] / "src")},
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "0"  # "a": the lock's optimal action
