"""The client classes; see the package docstring."""

from __future__ import annotations

import collections
from dataclasses import dataclass
from typing import Iterable, Iterator, Optional, Sequence, Union

import grpc

from . import advice_pb2 as pb
from . import advice_pb2_grpc as pb_grpc


@dataclass(frozen=True)
class Advice:
    """A teacher's action in one state."""

    state: int
    action: int
    budget_left: int
    charged: bool


@dataclass(frozen=True)
class StateError:
    """The fault of one state of a batch or stream (``code`` is a gRPC status code name)."""

    state: int
    code: str
    message: str


@dataclass(frozen=True)
class Budget:
    """A student's budget at one teacher."""

    student_id: str
    spent: int
    left: int
    total: int


class AdviceError(Exception):
    """A call failed as a whole; ``code`` is the gRPC status code name."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message

    @classmethod
    def of(cls, err: grpc.RpcError) -> "AdviceError":
        return cls(err.code().name, err.details() or "")


_CODE_NAMES = {c.value[0]: c.name for c in grpc.StatusCode}


def _result(r: pb.AdviseResult) -> Union[Advice, StateError]:
    if r.WhichOneof("result") == "advice":
        a = r.advice
        return Advice(a.state, a.action, a.budget_left, a.charged)
    e = r.error
    return StateError(e.state, _CODE_NAMES.get(e.code, str(e.code)), e.message)


class Teacher:
    """One teacher at ``addr`` (``host:port``), asked as ``student``.

    ``token`` is sent as ``authorization: Bearer TOKEN`` when given; ``fingerprint`` defaults to
    the one the teacher describes (pass your own task's to have a mismatch refused).
    ``credentials`` (``grpc.ssl_channel_credentials(...)``) makes the channel TLS.
    """

    def __init__(
        self,
        addr: str,
        student: str = "",
        token: Optional[str] = None,
        fingerprint: Optional[str] = None,
        timeout: float = 10.0,
        credentials: Optional[grpc.ChannelCredentials] = None,
    ):
        self.addr = addr
        self.student = student
        self.timeout = timeout
        self._metadata = (("authorization", f"Bearer {token}"),) if token else ()
        self._channel = (
            grpc.secure_channel(addr, credentials) if credentials else grpc.insecure_channel(addr)
        )
        self._stub = pb_grpc.TeacherStub(self._channel)
        self._fingerprint = fingerprint

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> "Teacher":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _call(self, method, request):
        try:
            return method(request, timeout=self.timeout, metadata=self._metadata)
        except grpc.RpcError as e:
            raise AdviceError.of(e) from None

    def describe(self) -> pb.DescribeResponse:
        """The task and policy (a ``DescribeResponse`` message)."""
        return self._call(self._stub.Describe, pb.DescribeRequest())

    @property
    def fingerprint(self) -> str:
        if self._fingerprint is None:
            self._fingerprint = self.describe().fingerprint
        return self._fingerprint

    def advise(self, state: int) -> Advice:
        """The teacher's action in ``state`` (charged the first time)."""
        r = self._call(
            self._stub.Advise,
            pb.AdviseRequest(student_id=self.student, fingerprint=self.fingerprint, state=state),
        )
        return Advice(r.state, r.action, r.budget_left, r.charged)

    def advise_batch(self, states: Sequence[int]) -> list:
        """One :class:`Advice` or :class:`StateError` per state, in order (``AdviseBatch``)."""
        r = self._call(
            self._stub.AdviseBatch,
            pb.AdviseBatchRequest(
                student_id=self.student, fingerprint=self.fingerprint, states=list(states)
            ),
        )
        return [_result(x) for x in r.results]

    def stream(self, states: Iterable[int]) -> Iterator[Union[Advice, StateError]]:
        """``AdviseStream``: the states are sent pipelined, results come back in order."""
        fp = self.fingerprint
        requests = (
            pb.AdviseRequest(student_id=self.student, fingerprint=fp, state=s) for s in states
        )
        try:
            for r in self._stub.AdviseStream(requests, timeout=self.timeout, metadata=self._metadata):
                yield _result(r)
        except grpc.RpcError as e:
            raise AdviceError.of(e) from None

    def budget(self) -> Budget:
        """This student's budget: spent, left, total."""
        r = self._call(self._stub.Budget, pb.BudgetRequest(student_id=self.student))
        return Budget(r.student_id, r.spent, r.left, r.total)


class Teachers:
    """Several teachers of one task, asked together; :meth:`vote` is the majority action."""

    def __init__(self, addrs: Sequence[str], student: str, **kwargs):
        self.teachers = [Teacher(a, student, **kwargs) for a in addrs]
        prints = {t.fingerprint for t in self.teachers}
        if len(prints) != 1:
            raise ValueError(f"the teachers serve different tasks: fingerprints {sorted(prints)}")

    def ask(self, state: int) -> list:
        """Every teacher's :class:`Advice` for ``state``, or the :class:`AdviceError` it gave."""
        out = []
        for t in self.teachers:
            try:
                out.append(t.advise(state))
            except AdviceError as e:
                out.append(e)
        return out

    def vote(self, state: int) -> Optional[int]:
        """The action most teachers advise in ``state`` (lowest action id on a tie), or None
        when no teacher answered (budgets spent, teachers down)."""
        counts = collections.Counter(a.action for a in self.ask(state) if isinstance(a, Advice))
        if not counts:
            return None
        best = max(counts.values())
        return min(a for a, n in counts.items() if n == best)

    def close(self) -> None:
        for t in self.teachers:
            t.close()
