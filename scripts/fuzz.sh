#!/usr/bin/env bash
# Release check: the mutation fuzz suite (tests/fuzz.rs) with many more cases per target than
# `cargo test` runs. Bounded: every case must finish within 10 s, and the whole run is deterministic
# (fixed seeds). Usage: scripts/fuzz.sh [CASES_PER_TARGET] (default 4096).
set -euo pipefail
cd "$(dirname "$0")/.."
FUZZ_CASES="${1:-4096}" cargo test --release --test fuzz -- --nocapture --test-threads 1
