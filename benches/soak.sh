#!/bin/bash
# Overload soak (BENCHMARKS.md, "Overload soak"): bench-latency at RATE Hz for SECONDS on one
# replay folder, sampling the process RSS (kB) every 10 s into OUT.rss; the table goes to
# OUT.table.
# Usage: benches/soak.sh DIR RATE SECONDS OUT (GPCD= the binary, default target/release/gpcd).
dir=$1; rate=$2; secs=$3; out=$4
${GPCD:-target/release/gpcd} bench-latency --replay "$dir" --rate "$rate" --seconds "$secs" > "$out.table" 2>&1 &
pid=$!
: > "$out.rss"
while kill -0 $pid 2>/dev/null; do
  awk -v t=$SECONDS '/VmRSS/ {print t, $2}' /proc/$pid/status >> "$out.rss" 2>/dev/null
  sleep 10
done
wait $pid; echo "rc=$?" >> "$out.table"
