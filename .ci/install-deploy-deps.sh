#!/usr/bin/env bash
# Installs what the container, Python and status-page tests need (issue 14), idempotently and
# quietly: Debian packages (podman and friends, debootstrap, chromium) and a venv inside the
# clone (.venv/) with the pinned PyPI packages of clients/python/requirements.txt.
set -euo pipefail
cd "$(dirname "$0")/.."
pkgs=(podman runc netavark aardvark-dns iptables debootstrap chromium python3-venv curl)
missing=()
for p in "${pkgs[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q 'install ok installed' || missing+=("$p")
done
if ((${#missing[@]})); then
    echo "apt-get install ${missing[*]}"
    apt-get update -qq >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
fi
py=/usr/bin/python3
[[ -x "$py" ]] || py=python3
if [[ ! -x .venv/bin/python ]]; then
    "$py" -m venv .venv
fi
.venv/bin/pip install --quiet --disable-pip-version-check -r clients/python/requirements.txt
