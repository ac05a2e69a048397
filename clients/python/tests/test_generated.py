"""The checked-in gRPC code is what grpcio-tools generates from proto/advice/v1/advice.proto."""

import os
import subprocess
import sys
from pathlib import Path


def test_generated_code_matches_the_proto():
    script = Path(__file__).resolve().parents[1] / "generate.sh"
    r = subprocess.run(["bash", str(script), "--check"], capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, PYTHON=sys.executable))
    assert r.returncode == 0, r.stdout + r.stderr
