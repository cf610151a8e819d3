#!/usr/bin/env bash
# Build and trace figures for the README and issue notes: every mesh × builder × thread count,
# 10^6 rays of each standard set, `envoy trace --reps 5` (medians of 5 runs after a warm-up).
# Usage: scripts/trace-figures.sh [MESH...]   (default: bunny and dragon from ../shared/meshes)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
cargo build --release -q
envoy=target/release/envoy
meshes=("$@")
if [ ${#meshes[@]} -eq 0 ]; then
  meshes=(../shared/meshes/bunny.ply ../shared/meshes/dragon.ply)
fi
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
printf '| mesh | triangles | builder | threads | rays | build ms | Mprims/s | SAH | trace ms | Mrays/s | nodes/ray | tris/ray |\n'
printf '|---|---:|---|---:|---|---:|---:|---:|---:|---:|---:|---:|\n'
for mesh in "${meshes[@]}"; do
  for kind in primary incoherent; do
    "$envoy" rays --mesh "$mesh" --kind "$kind" --count 1000000 --seed 1 --out "$work/$kind.rays" 2>/dev/null
  done
  for builder in sah lbvh; do
    for threads in 1 2; do
      for kind in primary incoherent; do
        "$envoy" trace --mesh "$mesh" --rays "$work/$kind.rays" --builder "$builder" --threads "$threads" \
          --reps 5 --counters --json |
          python3 -c 'import json,sys
d = json.load(sys.stdin)
cells = [sys.argv[1].split("/")[-1], d["triangles"], d["builder"], d["threads"], sys.argv[2],
         "%.1f" % d["build_ms"], "%.2f" % d["mprims_per_s"], "%.1f" % d["sah_cost"],
         "%.1f" % d["trace_ms"], "%.2f" % d["mrays_per_s"], "%.1f" % d["nodes_per_ray"],
         "%.2f" % d["triangles_per_ray"]]
print("| " + " | ".join(str(c) for c in cells) + " |")' "$mesh" "$kind"
      done
    done
  done
done
