#!/usr/bin/env python3
"""Query a teacher through gRPC server reflection only, the way grpcurl does.

Uses Python's grpcio-reflection client (which speaks the v1alpha reflection protocol): lists the
services, loads advice.v1.Teacher's descriptors from the server, builds the request messages
dynamically and calls Describe, Advise and Budget with no generated code and no .proto file.

    pip install grpcio grpcio-reflection protobuf
    python3 scripts/reflection_check.py 127.0.0.1:50051 [student] [state]
"""
import sys

import grpc
from google.protobuf import descriptor_pool, json_format, message_factory
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase


def main() -> None:
    addr = sys.argv[1] if len(sys.argv) > 1 else "127.0.0.1:50051"
    student = sys.argv[2] if len(sys.argv) > 2 else "py-student"
    state = int(sys.argv[3]) if len(sys.argv) > 3 else 1
    channel = grpc.insecure_channel(addr)
    db = ProtoReflectionDescriptorDatabase(channel)
    services = db.get_services()
    print("services:", ", ".join(services))
    assert "advice.v1.Teacher" in services, services
    pool = descriptor_pool.DescriptorPool(db)
    service = pool.FindServiceByName("advice.v1.Teacher")
    print("methods:", ", ".join(m.name for m in service.methods))

    def call(method: str, fields: dict):
        m = service.FindMethodByName(method)
        req_cls = message_factory.GetMessageClass(m.input_type)
        resp_cls = message_factory.GetMessageClass(m.output_type)
        stub = channel.unary_unary(
            f"/advice.v1.Teacher/{method}",
            request_serializer=lambda r: r.SerializeToString(),
            response_deserializer=resp_cls.FromString,
        )
        return json_format.MessageToDict(stub(req_cls(**fields)), preserving_proto_field_name=True)

    d = call("Describe", {})
    print("Describe:", d)
    print("Advise:", call("Advise", {"student_id": student, "fingerprint": d["fingerprint"], "state": state}))
    print("Advise again:", call("Advise", {"student_id": student, "fingerprint": d["fingerprint"], "state": state}))
    print("Budget:", call("Budget", {"student_id": student}))


if __name__ == "__main__":
    main()
