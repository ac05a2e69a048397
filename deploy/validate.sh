#!/usr/bin/env bash
# Validate the deployment material with the validators the package registries offer:
#   yamllint             (PyPI)    YAML syntax and style of compose.yaml and k8s/*.yaml
#   kubernetes-validate  (PyPI)    k8s/*.yaml against the Kubernetes API schemas, strict
#   docker-compose       (Debian)  compose.yaml against the Compose schema (`config -q`); the
#                                  `docker compose` plugin is used instead when it is installed
#   systemd-analyze      (Debian)  verify the units; `security --offline` scores their hardening
#   ShellCheck (shellcheck, Debian) the shell scripts here and in netns/
#   a static check of the Dockerfile (COPY sources exist, runtime stage is non-root)
# The image itself is built and run by deploy/build-image.sh and deploy/container-test.sh (podman,
# no registry; .ci/run runs them), not here.
#
#   deploy/validate.sh            run every check whose tool is installed (others: SKIP)
#   deploy/validate.sh --install  install the tools first (pip, apt-get), then run everything
# Exit status: 0 when no check failed.
set -uo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/.." && pwd)"
install=0
[[ "${1:-}" == "--install" ]] && install=1

if ((install)); then
    pip install --quiet yamllint kubernetes-validate
    if ! command -v docker-compose >/dev/null || ! command -v shellcheck >/dev/null \
        || ! command -v systemd-analyze >/dev/null; then
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq docker-compose shellcheck systemd >/dev/null
    fi
fi

pass=0 fail=0 skip=0
report() { # name status detail
    printf '%-28s %s%s\n' "$1" "$2" "${3:+  ($3)}"
    case "$2" in PASS) pass=$((pass + 1)) ;; FAIL) fail=$((fail + 1)) ;; SKIP) skip=$((skip + 1)) ;; esac
}
have() { command -v "$1" >/dev/null 2>&1; }
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

yamls=("$here/compose.yaml" "$here"/k8s/*.yaml)
manifests=()
for f in "$here"/k8s/*.yaml; do [[ "$(basename "$f")" == kustomization.yaml ]] || manifests+=("$f"); done

# 1. YAML lint.
if have yamllint; then
    if yamllint -s -d '{extends: default, rules: {line-length: {max: 120}, document-start: disable}}' \
        "${yamls[@]}" >"$tmp/yamllint" 2>&1; then
        report yamllint PASS "${#yamls[@]} files"
    else
        cat "$tmp/yamllint"; report yamllint FAIL
    fi
else report yamllint SKIP "pip install yamllint"; fi

# 2. Kubernetes schemas.
if have kubernetes-validate; then
    if kubernetes-validate --strict --quiet "${manifests[@]}" >"$tmp/kv" 2>&1 && ! grep -q ERROR "$tmp/kv"; then
        report kubernetes-validate PASS "${#manifests[@]} manifests, strict"
    else
        cat "$tmp/kv"; report kubernetes-validate FAIL
    fi
else report kubernetes-validate SKIP "pip install kubernetes-validate"; fi

# 3. Compose schema.
compose=()
if docker compose version >/dev/null 2>&1; then compose=(docker compose)
elif have docker-compose; then compose=(docker-compose); fi
if ((${#compose[@]})); then
    if "${compose[@]}" -f "$here/compose.yaml" config -q >"$tmp/compose" 2>&1; then
        n=$("${compose[@]}" -f "$here/compose.yaml" config --services 2>/dev/null | grep -c '^teacher-')
        if [[ "$n" == 10 ]]; then report "compose config" PASS "${compose[*]}, $n teachers"
        else report "compose config" FAIL "expected 10 teachers, found $n"; fi
        # Profile `replicated`: three replicas of one teacher over the ledger-db PostgreSQL.
        svcs=$("${compose[@]}" -f "$here/compose.yaml" --profile replicated config --services 2>&1)
        r=$(grep -c '^replica-' <<<"$svcs")
        if [[ "$r" == 3 ]] && grep -qx 'ledger-db' <<<"$svcs"; then
            report "compose replicated" PASS "$r replicas + ledger-db"
        else
            echo "$svcs"; report "compose replicated" FAIL "expected replica-1..3 and ledger-db, found $r replicas"
        fi
    else
        cat "$tmp/compose"; report "compose config" FAIL
    fi
else report "compose config" SKIP "apt-get install docker-compose"; fi

# 4. systemd units: verify (any message is a failure: verify exits 0 on unknown keys), and the
#    offline security score. ExecStart and the environment files are pointed at real files.
if have systemd-analyze; then
    bin="$root/target/release"
    [[ -x "$bin/teacher" ]] || bin="$tmp/bin"
    mkdir -p "$tmp/bin" "$tmp/units"
    for b in teacher student; do [[ -x "$bin/$b" ]] || { printf '#!/bin/sh\n' >"$bin/$b"; chmod +x "$bin/$b"; }; done
    for u in teacher@.service student.service; do
        sed -e "s|/usr/local/bin/|$bin/|g" -e "s|/etc/policy-advice/|$tmp/units/|g" "$here/systemd/$u" >"$tmp/units/$u"
    done
    cp "$here/systemd/teacher-1.env.example" "$tmp/units/teacher-1.env"
    cp "$here/systemd/student.env.example" "$tmp/units/student.env"
    ln -sf teacher@.service "$tmp/units/teacher@1.service"
    if (cd "$tmp/units" && systemd-analyze verify ./teacher@1.service ./student.service) >"$tmp/verify" 2>&1 \
        && [[ ! -s "$tmp/verify" ]]; then
        report "systemd-analyze verify" PASS "teacher@1, student"
    else
        cat "$tmp/verify"; report "systemd-analyze verify" FAIL
    fi
    ok=1 scores=""
    for u in teacher@1.service student.service; do
        line=$(cd "$tmp/units" && systemd-analyze security --offline=true --threshold=20 "./$u" 2>&1 | grep 'Overall exposure')
        rc=$(cd "$tmp/units" && systemd-analyze security --offline=true --threshold=20 "./$u" >/dev/null 2>&1; echo $?)
        scores+="${u%%.service} ${line##*: } "
        [[ "$rc" == 0 ]] || ok=0
    done
    if ((ok)); then report "systemd-analyze security" PASS "${scores% }; threshold 2.0"
    else report "systemd-analyze security" FAIL "${scores% }; threshold 2.0"; fi
else report "systemd-analyze" SKIP "apt-get install systemd"; fi

# 5. Shell scripts.
if have shellcheck; then
    if shellcheck -x "$here"/*.sh "$here"/netns/*.sh "$root/scripts/status-page-test.sh" \
        "$root/.ci/install-deploy-deps.sh" "$root/clients/python/generate.sh" >"$tmp/sc" 2>&1; then
        report shellcheck PASS
    else
        cat "$tmp/sc"; report shellcheck FAIL
    fi
else report shellcheck SKIP "apt-get install shellcheck"; fi

# 6. Dockerfile: every COPY source (outside --from stages) exists; the last stage runs as non-root.
df="$here/Dockerfile"
missing=""
while read -r src; do
    [[ -e "$root/$src" ]] || missing+=" $src"
done < <(grep -E '^COPY ' "$df" | grep -v -- '--from=' | awk '{for (i = 2; i < NF; i++) print $i}')
last_user=$(awk '/^FROM /{u=""} /^USER /{u=$2} END{print u}' "$df")
if [[ -z "$missing" && -n "$last_user" && "$last_user" != root && "$last_user" != 0* ]]; then
    report "Dockerfile (static)" PASS "COPY sources exist, runtime USER $last_user"
else
    report "Dockerfile (static)" FAIL "missing:${missing:- none}; runtime USER '${last_user}'"
fi
if docker info >/dev/null 2>&1; then
    report "docker build" SKIP "an engine is reachable: run docker build -f deploy/Dockerfile ."
else
    report "docker build" SKIP "no Docker engine here: deploy/build-image.sh builds it with podman"
fi

echo "$pass passed, $fail failed, $((skip)) skipped"
((fail == 0)) || exit 1
exit 0
