#!/usr/bin/env bash
# Runs fuzz targets one after the other on stable Rust, each for RUNS executions
# (default ten million), at low priority, from the committed seeds in fuzz/seeds/TARGET
# into the working corpus fuzz/corpus/TARGET (not committed).
#
#   fuzz/run.sh                      # every target, 10 000 000 executions each
#   RUNS=100000 fuzz/run.sh world_map mission_spec
#
# A crash stops the script; its input is in fuzz/artifacts/TARGET/ and
# `cargo fuzz run --sanitizer none TARGET fuzz/artifacts/TARGET/crash-…` replays it.
set -euo pipefail
cd "$(dirname "$0")/.."
runs="${RUNS:-10000000}"
if [ "$#" -gt 0 ]; then
    targets=("$@")
else
    mapfile -t targets < <(cargo fuzz list)
fi
for target in "${targets[@]}"; do
    mkdir -p "fuzz/corpus/$target" "fuzz/seeds/$target"
    extra=()
    # The whole camera frame among the seeds is 57 KB; small frames find the same paths
    # far faster (a longer seed is cut to this length when loaded).
    [ "$target" = camera_socket ] && extra+=(-max_len=4096)
    echo "== $target: $runs executions"
    nice -n 10 cargo fuzz run --sanitizer none "$target" \
        "fuzz/corpus/$target" "fuzz/seeds/$target" -- \
        -runs="$runs" -timeout=10 -rss_limit_mb=2048 -print_final_stats=1 "${extra[@]}"
done
