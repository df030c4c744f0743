#!/usr/bin/env bash
# Creates the peers' Python environment (benches/peers/.venv) and, where apt works, installs
# Debian's pcl-tools. Idempotent: re-running only installs what is missing. Writes what
# installed and what did not to benches/peers/.venv/INSTALLED.txt.
#
#   bash benches/peers/setup.sh            # venv + pip packages + apt packages
#   PEERS_NO_APT=1 bash benches/peers/setup.sh   # skip apt-get (no root)
set -uo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
venv="$here/.venv"
log="$venv/INSTALLED.txt"

if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv" || { echo "error: python3 -m venv failed (install python3-venv)" >&2; exit 2; }
fi
"$venv/bin/python" -m pip install --quiet --upgrade pip >/dev/null 2>&1 || true
: >"$log"

# Debian packages: open3d's wheel links libusb-1.0 (and needs libgomp / libGL for import);
# pcl-tools provides pcl_mls_smoothing and friends.
if [ -z "${PEERS_NO_APT:-}" ] && command -v apt-get >/dev/null; then
    SUDO=""
    [ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null && SUDO="sudo"
    $SUDO apt-get update -qq >/dev/null 2>&1 || true
    for pkg in libusb-1.0-0 libgomp1 libgl1 pcl-tools; do
        if dpkg -s "$pkg" >/dev/null 2>&1 ||
            DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "$pkg" >/dev/null 2>&1; then
            echo "apt $pkg: ok" >>"$log"
        else
            echo "apt $pkg: FAILED" >>"$log"
        fi
    done
fi

# numpy first (every peer needs it), then each peer on its own so one failure does not
# block the others.
for pkg in numpy open3d cgal point-cloud-utils; do
    if "$venv/bin/python" -m pip install --quiet "$pkg" >"$venv/pip-$pkg.log" 2>&1; then
        ver="$("$venv/bin/python" -m pip show "$pkg" 2>/dev/null | awk '/^Version:/{print $2}')"
        echo "pip $pkg: ok $ver" >>"$log"
    else
        echo "pip $pkg: FAILED (see $venv/pip-$pkg.log)" >>"$log"
    fi
done

# Import checks: installed is not the same as usable.
for mod in open3d CGAL point_cloud_utils; do
    if "$venv/bin/python" -c "import $mod" >"$venv/import-$mod.log" 2>&1; then
        echo "import $mod: ok" >>"$log"
    else
        echo "import $mod: FAILED ($(tail -n 1 "$venv/import-$mod.log"))" >>"$log"
    fi
done
if command -v pcl_mls_smoothing >/dev/null; then
    echo "pcl_mls_smoothing: $(command -v pcl_mls_smoothing)" >>"$log"
else
    echo "pcl_mls_smoothing: not found" >>"$log"
fi
cat "$log"
