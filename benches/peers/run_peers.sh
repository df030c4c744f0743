#!/usr/bin/env bash
# Runs every peer on the PU-Net test inputs (or on any list of .xyz files) and scores them.
#
#   bash benches/peers/run_peers.sh OUT_DIR [INPUT.xyz ...]
#
# Without inputs it uses the score-denoise test inputs at 1/2/3 % noise from
# $GPCD_DATA (default /work/data/PointCloudDenoise-data), writing OUT_DIR/<level>/<peer>/.
# Resumable: finished clouds are skipped. PEERS=cgal-jet,pcl-mls limits the peers.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
out="${1:?usage: run_peers.sh OUT_DIR [INPUT.xyz ...]}"
shift
[ -x "$here/.venv/bin/python" ] || bash "$here/setup.sh"
py="$here/.venv/bin/python"
peers_arg=()
[ -n "${PEERS:-}" ] && peers_arg=(--peers "$PEERS")
if [ "$#" -gt 0 ]; then
    "$py" "$here/peers.py" --out "$out" "${peers_arg[@]}" "$@"
    exit
fi
data="${GPCD_DATA:-/work/data/PointCloudDenoise-data}"
gt="$data/PUNet/pointclouds/test/10000_poisson"
for level in ${LEVELS:-0.01 0.02 0.03}; do
    inputs=("$data/examples/PUNet_10000_poisson_$level"/*.xyz)
    "$py" "$here/peers.py" --out "$out/$level" "${peers_arg[@]}" "${inputs[@]}"
    methods=("noisy=$data/examples/PUNet_10000_poisson_$level")
    for d in "$out/$level"/*/; do methods+=("$(basename "$d")=$d"); done
    "$py" "$here/score.py" --gt-dir "$gt" "${methods[@]}" | tee "$out/$level/scores.tsv"
done
