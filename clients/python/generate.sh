#!/usr/bin/env bash
# Regenerate the gRPC code of advice_client from proto/advice/v1/advice.proto with grpcio-tools
# (the version pinned in requirements.txt). `generate.sh --check` regenerates into a temporary
# folder and fails if the checked-in files differ (CI runs that).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../.." && pwd)"
python="${PYTHON:-python3}"
pkg="$here/src/advice_client"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
"$python" -m grpc_tools.protoc -I "$root/proto" --python_out="$tmp" --grpc_python_out="$tmp" \
    "$root/proto/advice/v1/advice.proto"
# The generated service module imports its messages as a top-level package; make it relative.
sed -i 's/^from advice\.v1 import advice_pb2 as/from . import advice_pb2 as/' "$tmp/advice/v1/advice_pb2_grpc.py"
if [[ "${1:-}" == --check ]]; then
    for f in advice_pb2.py advice_pb2_grpc.py; do
        diff -u "$pkg/$f" "$tmp/advice/v1/$f" || { echo "generate.sh: $f is stale: run clients/python/generate.sh" >&2; exit 1; }
    done
    echo "generated code matches proto/advice/v1/advice.proto"
else
    cp "$tmp/advice/v1/advice_pb2.py" "$tmp/advice/v1/advice_pb2_grpc.py" "$pkg/"
fi
