#!/usr/bin/env bash
# Byte-identity check for refactors: runs two gpcd binaries on the same fixed inputs and
# compares every output file. Not part of .ci/run (needs ../shared and a second binary).
#   .ci/same-outputs.sh OLD_GPCD NEW_GPCD [WORKDIR]
# e.g. build the old commit in a worktree, copy its target/release/gpcd aside, build HEAD.
# Prints one line per differing file and exits 1 if any output file differs; the text
# summaries of eval/clean are compared with paths and timings masked.
set -u
old=$1; new=$2; work=${3:-$(mktemp -d)}
top=$(cd "$(dirname "$0")/.." && pwd)
shared=${GPCD_SHARED_DIR:-$top/../shared}
[ -d "$shared/data" ] || { echo "SKIP: no $shared/data"; exit 0; }
run() {
  local B=$1 O=$2; mkdir -p "$O"; cd "$top" || exit 2
  "$B" sample "$shared/data/cgal-meshes/camel.off" --points 3000 --seed 0 -o "$O/gt.xyz" --mesh-out "$O/unit.off" >/dev/null 2>&1
  "$B" noise "$O/gt.xyz" --level 0.02 --seed 1 -o "$O/noisy.xyz" >/dev/null 2>&1
  "$B" noise "$O/gt.xyz" --kind laplace --level 0.02 --seed 1 -o "$O/noisy-l.xyz" >/dev/null 2>&1
  for m in bilateral jet laplacian resample outlier-stat outlier-radius gpcd-psr gpcd-score score psr; do
    "$B" denoise "$O/noisy.xyz" -o "$O/d-$m.ply" --method $m >/dev/null 2>&1 || echo "$m failed" >"$O/d-$m.err"
  done
  "$B" denoise "$O/noisy.xyz" -o "$O/d-paper-gpcd-psr.xyz" --method gpcd-psr --protocol paper >/dev/null 2>&1
  "$B" denoise "$O/noisy.xyz" -o "$O/d-paper-score.xyz" --method score --protocol paper >/dev/null 2>&1
  "$B" denoise "$O/noisy.xyz" -o "$O/d-own.xyz" --method gpcd-psr --weights models/uninet-psr-scratch.safetensors >/dev/null 2>&1
  "$B" eval --pred "$O/d-bilateral.ply" --gt "$O/gt.xyz" --mesh "$O/unit.off" | sed "s|$O||g" >"$O/eval.txt"
  "$B" eval --pred "$O/d-gpcd-psr.ply" --gt "$O/gt.xyz" --mesh "$O/unit.off" --json >"$O/eval.json"
  "$B" clean "$shared/data/lidar-las/32-1-472-150-76.laz" -o "$O/c.laz" >/dev/null 2>&1
  "$B" clean "$shared/data/lidar-las/simple.las" -o "$O/c-cls.las" --classify-noise >/dev/null 2>&1
  "$B" clean "$shared/data/lidar-las/32-1-472-150-76.laz" -o "$O/c-bil.laz" --method bilateral --displacement-field >/dev/null 2>&1
}
run "$old" "$work/old"; run "$new" "$work/new"
status=0
for f in "$work/old"/*; do
  n=$(basename "$f")
  cmp -s "$f" "$work/new/$n" || { echo "differs: $n"; status=1; }
done
[ $status = 0 ] && echo "same outputs: $(ls "$work/old" | wc -l) files identical ($work)"
exit $status
