#!/usr/bin/env bash
# Builds the SemanticKITTI fixture benchmark's root out of symlinks (nothing is copied):
# sequences/00 with the full scans 000000-000002 of semantickitti/ and the range-view scans
# 000003-000020 of semantickitti-rangeview/, with the sequence's poses, times and calibration.
# Usage: scripts/semantickitti-fixture.sh [DATA] [ROOT]
#   DATA  the shared fixtures (default ../shared/data), ROOT the root to make (default data/semantickitti-fixture)
set -euo pipefail
data=$(realpath "${1:-../shared/data}")
root=${2:-data/semantickitti-fixture}
full=$data/semantickitti/sequences/00
range=$data/semantickitti-rangeview/sequences/00
for f in "$full/poses.txt" "$range/velodyne/000020.bin"; do
    [ -e "$f" ] || { echo "error: $f is missing: is $data the shared fixtures folder?" >&2; exit 1; }
done
seq=$root/sequences/00
mkdir -p "$seq/velodyne" "$seq/labels"
for i in $(seq -f %06g 0 20); do
    src=$range
    [ "$i" -le 2 ] && src=$full
    ln -sfn "$src/velodyne/$i.bin" "$seq/velodyne/$i.bin"
    ln -sfn "$src/labels/$i.label" "$seq/labels/$i.label"
done
for f in poses.txt times.txt calib.txt; do ln -sfn "$full/$f" "$seq/$f"; done
echo "$root: sequence 00, scans 000000-000020 ($(ls "$seq/velodyne" | wc -l) scans)"
