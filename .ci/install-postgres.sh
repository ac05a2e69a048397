#!/usr/bin/env bash
# Installs Debian's PostgreSQL server for the shared-ledger tests (tests/pg_ledger.rs, issue 16)
# when it is missing. The tests start their own throwaway server (initdb in a temp folder, a unix
# socket, stopped at the end; as the `postgres` user when run as root); nothing is left running.
set -euo pipefail
if ! compgen -G "/usr/lib/postgresql/*/bin/initdb" >/dev/null; then
    echo "apt-get install postgresql"
    apt-get update -qq >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql >/dev/null
fi
# Debian's package may start its own cluster where an init system runs: the tests do not use it.
ls -d /usr/lib/postgresql/*/bin
