#!/usr/bin/env bash
# The full comparison in one command: Envoy against Embree and the Rust BVH crates on the same
# meshes and rays, and the seed's Tables 2, 3 and 4. Writes three reports (Markdown, CSV, SVG
# plots) into bench/results (or $OUT), named after the date and the machine:
#   <date>-<machine>.md           traversal and builds: sphere, dragon, sponza; every Envoy
#                                 builder and layout variant, Embree LOW/MEDIUM/HIGH and its
#                                 8/16-ray packets, obvhs, bvh, parry3d
#   <date>-<machine>-clusters.md  Table 4: {no clusters, BVH, Z-curve, METIS} x {SAH, LBVH}
#   <date>-<machine>-build.md     Tables 2 and 3 (build only): dragon, bunny, sphere, the 3.5M
#                                 dragon
#
#   bash bench/full.sh                 # everything, 10^6 rays per set, medians of 5
#   REPS=3 COUNT=100000 bash bench/full.sh traversal   # a quicker look at one part
#
# Needs Embree 3 (Debian/Ubuntu: apt-get install libembree-dev) and ../shared/meshes. Takes
# about an hour on a 2-core machine; run it on a quiet one (other work slows every peer of a
# repetition alike, but a noisy run still has wide spreads).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

OUT=${OUT:-bench/results}
REPS=${REPS:-5}
WARMUP=${WARMUP:-1}
COUNT=${COUNT:-1000000}
THREADS=${THREADS:-1,2}
MESHES=${MESHES:-../shared/meshes}
PARTS=("$@")
if [ ${#PARTS[@]} -eq 0 ]; then PARTS=(traversal clusters build); fi

for m in dragon.ply bunny.ply sponza_dabrovic.ply dragon_loop1_3.5M.ply.zst; do
    test -f "$MESHES/$m" || { echo "full.sh: $MESHES/$m not found (set MESHES)" >&2; exit 1; }
done

cargo build --release -p envoy-bench --features all-peers
bench() {
    ./target/release/envoy-bench --threads "$THREADS" --reps "$REPS" --warmup "$WARMUP" \
        --out "$OUT" "$@" >/dev/null
}

for part in "${PARTS[@]}"; do
    echo "== $part ($(date -u +%H:%M) UTC)" >&2
    case "$part" in
    traversal)
        bench --count "$COUNT" \
            --mesh builtin:sphere --mesh "$MESHES/dragon.ply" --mesh "$MESHES/sponza_dabrovic.ply" \
            --peers envoy-binned,envoy-binned-p16,envoy-binned-bvh8q,envoy-binned-bvh2,envoy-binned-bvh2-stackless,envoy-sbvh,envoy-sbvh-p16,envoy-trbvh,envoy-ploc,envoy-lbvh,envoy-morton,embree-low,embree-medium,embree-high,embree-medium-p16,embree-high-p16,embree-medium-p8,obvhs-cwbvh-medium,bvh-sah,parry-binned
        ;;
    clusters)
        bench --count "$COUNT" --rays primary,incoherent,center --suffix clusters \
            --mesh builtin:sphere --mesh "$MESHES/bunny.ply" --mesh "$MESHES/dragon.ply" \
            --peers envoy-sah,envoy-lbvh,envoy-sah-bvh64,envoy-sah-morton64,envoy-sah-metis64,envoy-lbvh-bvh64,envoy-lbvh-morton64,envoy-lbvh-metis64,embree-medium
        ;;
    build)
        bench --rays none --suffix build \
            --mesh "$MESHES/dragon.ply" --mesh "$MESHES/bunny.ply" --mesh builtin:sphere \
            --mesh "$MESHES/dragon_loop1_3.5M.ply.zst" \
            --peers envoy-sah-bvh2,envoy-binned-bvh2,envoy-lbvh-bvh2,envoy-ploc-bvh2,envoy-trbvh-bvh2,envoy-sbvh-bvh2,envoy-binned,envoy-lbvh,envoy-morton,embree-low,embree-medium,embree-high
        ;;
    *)
        echo "full.sh: unknown part '$part' (traversal, clusters, build)" >&2
        exit 1
        ;;
    esac
done
echo "== done ($(date -u +%H:%M) UTC); reports in $OUT" >&2
