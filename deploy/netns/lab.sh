#!/usr/bin/env bash
# A multi-host lab on one machine, without containers: network namespaces joined by veth links
# to a bridge that lives in a namespace of its own, so that nothing is added to the host's own
# network and no packet can leave the lab. Needs root and iproute2 (ip, tc).
#
#   lab.sh up PREFIX N             hosts PREFIX-t0..t(N-1) (10.213.0.10+i) and PREFIX-st
#                                  (10.213.0.2) on the switch PREFIX-sw; prints "host address"
#   lab.sh down PREFIX             remove every namespace PREFIX-* and /etc/netns/PREFIX-*
#   lab.sh cut PREFIX HOST         unplug HOST's cable (its switch port goes down): a partition
#   lab.sh heal PREFIX HOST        plug it back in
#   lab.sh slow PREFIX HOST MS     add MS milliseconds of delay to everything HOST sends
#                                  (tc netem); exit 3 when the kernel has no netem qdisc
#   lab.sh fast PREFIX HOST        remove the delay
#   lab.sh alias PREFIX HOST CIDR  give HOST a second address
#   lab.sh hosts PREFIX HOST NAME ADDR...
#                                  make NAME resolve to ADDR... inside HOST (an /etc/hosts that
#                                  `ip netns exec` mounts over the host's; rewritten in place, so
#                                  running programs see changes on their next lookup)
#   lab.sh exec PREFIX HOST CMD... run CMD inside HOST
#
# PREFIX names this lab's namespaces (letters, digits, '-'; at most 20 characters), so several
# labs can exist at once. Addresses are from 10.213.0.0/24 and live only on the lab's veths.
set -euo pipefail

die() { echo "lab.sh: $*" >&2; exit 2; }
check_prefix() {
    [[ "$1" =~ ^[A-Za-z0-9-]{1,20}$ ]] || die "bad prefix '$1' (letters, digits, '-', at most 20)"
}
ns() { echo "$1-$2"; }
addr_of() { # PREFIX HOST -> address
    case "$2" in
        st) echo 10.213.0.2 ;;
        t[0-9]*) local i=${2#t}; ((i < 200)) || die "host $2: at most 200 teachers"; echo "10.213.0.$((10 + i))" ;;
        *) die "unknown host $2 (t<i> or st)" ;;
    esac
}

cmd="${1:-}"
[[ -n "$cmd" ]] || die "usage: lab.sh up|down|cut|heal|slow|fast|alias|hosts|exec PREFIX ..."
shift
prefix="${1:-}"
[[ -n "$prefix" ]] || die "$cmd: give a PREFIX"
check_prefix "$prefix"
shift

add_host() { # PREFIX HOST
    local n; n=$(ns "$1" "$2")
    ip netns add "$n"
    ip -n "$n" link set lo up
    ip -n "$(ns "$1" sw)" link add "$2" type veth peer name eth0 netns "$n"
    ip -n "$(ns "$1" sw)" link set "$2" master br0 up
    ip -n "$n" addr add "$(addr_of "$1" "$2")/24" dev eth0
    ip -n "$n" link set eth0 up
    echo "$2 $(addr_of "$1" "$2")"
}

case "$cmd" in
    up)
        count="${1:-}"
        if ! [[ "$count" =~ ^[0-9]+$ ]] || ((count < 1)); then die "up: give the number of teacher hosts"; fi
        sw=$(ns "$prefix" sw)
        ip netns add "$sw"
        ip -n "$sw" link set lo up
        ip -n "$sw" link add br0 type bridge
        ip -n "$sw" link set br0 up
        add_host "$prefix" st
        for ((i = 0; i < count; i++)); do add_host "$prefix" "t$i"; done
        ;;
    down)
        for n in $(ip netns list | awk '{print $1}' | grep -E "^${prefix}-(sw|st|t[0-9]+)$" || true); do
            ip netns del "$n" || true
        done
        for d in /etc/netns/"$prefix"-*; do if [[ -d "$d" ]]; then rm -rf "$d"; fi; done
        rmdir /etc/netns 2>/dev/null || true
        ;;
    cut | heal)
        host="${1:-}"; addr_of "$prefix" "$host" >/dev/null
        state=down; [[ "$cmd" == heal ]] && state=up
        ip -n "$(ns "$prefix" sw)" link set "$host" "$state"
        ;;
    slow)
        host="${1:-}"; ms="${2:-}"; addr_of "$prefix" "$host" >/dev/null
        [[ "$ms" =~ ^[0-9]+$ ]] || die "slow: give the delay in milliseconds"
        if ! out=$(ip netns exec "$(ns "$prefix" "$host")" tc qdisc replace dev eth0 root netem delay "${ms}ms" 2>&1); then
            echo "lab.sh: tc netem failed: $out" >&2
            if grep -qiE 'unknown|not supported|No such file' <<<"$out"; then exit 3; fi
            exit 1
        fi
        ;;
    fast)
        host="${1:-}"; addr_of "$prefix" "$host" >/dev/null
        ip netns exec "$(ns "$prefix" "$host")" tc qdisc del dev eth0 root 2>/dev/null || true
        ;;
    alias)
        host="${1:-}"; cidr="${2:-}"; addr_of "$prefix" "$host" >/dev/null
        [[ "$cidr" =~ ^10\.213\.0\.[0-9]+/24$ ]] || die "alias: give an address of the lab, 10.213.0.X/24"
        ip -n "$(ns "$prefix" "$host")" addr add "$cidr" dev eth0
        ;;
    hosts)
        host="${1:-}"; name="${2:-}"; addr_of "$prefix" "$host" >/dev/null
        [[ "$name" =~ ^[A-Za-z0-9.-]+$ ]] || die "hosts: give a host name"
        shift 2
        dir="/etc/netns/$(ns "$prefix" "$host")"
        mkdir -p "$dir"
        # Rewrite in place (same inode): a bind mount made by a running `ip netns exec` keeps
        # showing this file.
        {
            echo "127.0.0.1 localhost"
            for a in "$@"; do
                [[ "$a" =~ ^10\.213\.0\.[0-9]+$ ]] || die "hosts: $a is not an address of the lab"
                echo "$a $name"
            done
        } >"$dir/hosts"
        ;;
    exec)
        host="${1:-}"; addr_of "$prefix" "$host" >/dev/null
        shift
        exec ip netns exec "$(ns "$prefix" "$host")" "$@"
        ;;
    *) die "unknown command $cmd" ;;
esac
