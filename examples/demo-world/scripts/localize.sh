#!/usr/bin/env bash
# Runs `weights-tool db localize` over demo towns with the bundled demo models:
#
#   examples/demo-world/scripts/localize.sh tune             # choose the filter's parameters
#   examples/demo-world/scripts/localize.sh evaluate         # unseen towns 1-8, plain and kidnapped
#   examples/demo-world/scripts/localize.sh evaluate f32     # the same with the f32 blobs
#
# `tune` runs a grid of filter parameters over towns of the training protocol (100-108:
# the validation town and training towns; the models are evaluated on none of them), plain
# and kidnapped; `evaluate` runs the defaults (LocalizerConfig::DEFAULT) over towns the
# models never saw. Extra arguments go to `db localize` (for instance `--json`). Towns are
# generated under target/demo-towns/<seed> (k<seed>: kidnapped) when missing; blobs under
# target/demo-blobs/. RUN=resnet selects the baseline models; SEEDS="2 3" other towns.
# docs/evaluation.md explains the figures and how to choose the parameters for another map.
set -euo pipefail
cd "$(dirname "$0")/../../.."
MODE=${1:-evaluate}
PRECISION=${2:-int8}
shift $(($# < 2 ? $# : 2))
RUN=${RUN:-ae_spherical}
TOWNS=target/demo-towns
BLOBS=target/demo-blobs
cargo build --release -q -p weights-tool -p demo-world
W=target/release/weights-tool

# town SEED [--kidnap]: the directory of a demo town, generated when missing.
town() {
    local dir=$TOWNS/${2:+k}$1
    [ -f "$dir/poses.csv" ] || target/release/demo-world --seed "$1" ${2:-} --out "$dir" >&2
    echo "$dir"
}

# The blobs: int8 calibrated as the main job calibrates (every pose of training town 101
# whose id is a multiple of 4), or f32.
CALIB=$(town 101)
calib() { awk -F, -v dir="$CALIB/$1" -v ext="$2" 'NR > 1 && $1 % 4 == 0 { print dir "/" $1 ext }' \
    "$CALIB/poses.csv"; }
mkdir -p $BLOBS
IMG=$BLOBS/image_${RUN}_$PRECISION.blob
PTS=$BLOBS/point_${RUN}_$PRECISION.blob
MODELS=examples/demo-world/models
if [ "$PRECISION" = int8 ]; then
    $W convert $MODELS/image_$RUN.pth.tar -o "$IMG" --input-size 64x128 --precision int8 \
        --u8-input --calib $(calib images .png) >&2
    $W convert $MODELS/point_$RUN.ckpt -o "$PTS" --points 1024 --precision int8 \
        --calib $(calib submaps .bin) >&2
else
    $W convert $MODELS/image_$RUN.pth.tar -o "$IMG" --input-size 64x128 >&2
    $W convert $MODELS/point_$RUN.ckpt -o "$PTS" --points 1024 >&2
fi

case $MODE in
    tune)
        SEEDS=${SEEDS:-100 101 102 103 104 105 106 107 108}
        GRID=(--temperature 0.25,0.5,1 --likelihood-floor 0.1,0.2,0.35
              --uniform-mix 1e-3,1e-2 --turn-probability 0,1e-3)
        ;;
    evaluate)
        SEEDS=${SEEDS:-1 2 3 4 5 6 7 8}
        GRID=()
        ;;
    *)
        echo "usage: $0 tune|evaluate [int8|f32] [db localize options]" >&2
        exit 2
        ;;
esac
DATA=""
for s in $SEEDS; do DATA="$DATA,$(town "$s"),$(town "$s" --kidnap)"; done
$W db localize --image-model "$IMG" --point-model "$PTS" --data "${DATA#,}" "${GRID[@]}" "$@"
