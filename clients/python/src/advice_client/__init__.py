"""A small Python client for policy-advice teachers (gRPC service ``advice.v1.Teacher``).

Ask teachers in three lines::

    from advice_client import Teachers
    teachers = Teachers(["127.0.0.1:50051", "127.0.0.1:50052"], student="s1")
    print(teachers.vote(7))    # the majority action of the teachers in state 7

One teacher, every RPC::

    from advice_client import Teacher
    t = Teacher("127.0.0.1:50051", student="s1")
    t.describe()               # task, fingerprint, states, actions, policy, budget
    t.advise(17)               # Advice(state=17, action=..., budget_left=..., charged=True)
    t.advise_batch([1, 2, 3])  # one Advice or StateError per state
    list(t.stream([4, 5, 6]))  # AdviseStream, pipelined
    t.budget()                 # Budget(student_id='s1', spent=..., left=..., total=...)

Errors of a whole call raise :class:`AdviceError` (its ``code`` is the gRPC status code name,
for example ``"RESOURCE_EXHAUSTED"``); a batch or stream gives a per-state fault as a
:class:`StateError` in place of that state's :class:`Advice`. The generated code is
``advice_client.advice_pb2`` / ``advice_client.advice_pb2_grpc`` (``generate.sh``).
"""

from .client import Advice, AdviceError, Budget, StateError, Teacher, Teachers

__all__ = ["Advice", "AdviceError", "Budget", "StateError", "Teacher", "Teachers"]
