# shellcheck shell=bash
# Source this file to point podman at a private scratch folder: images, containers, volumes,
# networks, run and temp files all live under $PODMAN_SCRATCH (default: .scratch/podman in the
# repository), so nothing global of the host's podman is read or written.
#
#   . deploy/podman-env.sh            # then podman ... as usual
#
# Settings this kind of host needs (issue 14):
#   * runtime runc: crun 1.8 refuses the hybrid cgroup v1+v2 host ("cgroups in hybrid mode not
#     supported");
#   * default_ulimits: nofile at the current hard limit and nproc 32768 (root here lacks
#     CAP_SYS_RESOURCE, so podman's default of raising them fails);
#   * cgroupfs and file events: no systemd here.

_pa_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PODMAN_SCRATCH="${PODMAN_SCRATCH:-$_pa_root/.scratch/podman}"
mkdir -p "$PODMAN_SCRATCH"/{storage,run,tmp,volumes,networks,conf}
PODMAN_SCRATCH="$(cd "$PODMAN_SCRATCH" && pwd)"
_pa_nofile="$(ulimit -Hn)"
[[ "$_pa_nofile" == unlimited ]] && _pa_nofile=1048576
_pa_driver="${PODMAN_STORAGE_DRIVER:-overlay}"

cat >"$PODMAN_SCRATCH/conf/storage.conf" <<EOF
[storage]
driver = "$_pa_driver"
graphroot = "$PODMAN_SCRATCH/storage"
runroot = "$PODMAN_SCRATCH/run"
EOF

cat >"$PODMAN_SCRATCH/conf/containers.conf" <<EOF
[containers]
default_ulimits = ["nofile=$_pa_nofile:$_pa_nofile", "nproc=32768:32768"]
log_driver = "k8s-file"

[engine]
runtime = "runc"
cgroup_manager = "cgroupfs"
events_logger = "file"
events_logfile_path = "$PODMAN_SCRATCH/run/events.log"
tmp_dir = "$PODMAN_SCRATCH/tmp"
volume_path = "$PODMAN_SCRATCH/volumes"
static_dir = "$PODMAN_SCRATCH/storage/libpod"

[network]
network_backend = "netavark"
network_config_dir = "$PODMAN_SCRATCH/networks"
EOF

# No registry is reachable: never pull, and resolve short names only to localhost/.
cat >"$PODMAN_SCRATCH/conf/registries.conf" <<EOF
unqualified-search-registries = ["localhost"]
short-name-mode = "permissive"
EOF

# debootstrap, iptables (used by netavark) and friends live in sbin.
case ":$PATH:" in *:/usr/sbin:*) ;; *) PATH="$PATH:/usr/local/sbin:/usr/sbin:/sbin" ;; esac
export PATH PODMAN_SCRATCH
export CONTAINERS_STORAGE_CONF="$PODMAN_SCRATCH/conf/storage.conf"
export CONTAINERS_CONF="$PODMAN_SCRATCH/conf/containers.conf"
export CONTAINERS_REGISTRIES_CONF="$PODMAN_SCRATCH/conf/registries.conf"
export TMPDIR="$PODMAN_SCRATCH/tmp"
unset _pa_root _pa_nofile _pa_driver
