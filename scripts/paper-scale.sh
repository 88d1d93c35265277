#!/usr/bin/env bash
# The paper's full recipe (Sec. IV-B) on a CUDA machine: full-size simulated
# set01 and set02, ResNet-34 (ImageNet weights if given), 256 x 256 crops,
# 1024 scan points, d_I = d_P = 256, batch 256, Adam lr = wd = 1e-4,
# 1000 epochs, evaluation every 100 epochs (Fig. 7's points).
# N_h = 2, N_l = 6 on set01 (the highlighted (256, 256) setting of Table V,
# the paper's N_h / N_l grid) and N_h = N_l = 2 on set02 (Fig. 7).
#
#   RESNET34=resnet34.safetensors scripts/paper-scale.sh
#
# RESNET34: torchvision's resnet34 state_dict saved with safetensors, e.g.
#   python -c "import torchvision, safetensors.torch as st; \
#     st.save_file(torchvision.models.resnet34(weights='IMAGENET1K_V1').state_dict(), 'resnet34.safetensors')"
# The paper starts from ImageNet weights, so the script refuses to run
# without RESNET34 unless told `--from-scratch` (random backbone weights:
# not the paper's setting, and its numbers are not comparable to Tables III-V).
# Output layout as scripts/compare.sh (under $OUT, default runs/paper).
set -euo pipefail

from_scratch=0
for arg in "$@"; do
  case $arg in
    --from-scratch) from_scratch=1 ;;
    -h|--help) sed -n '2,/^set -euo/p' "$0" | sed '$d'; exit 0 ;;
    *) echo "paper-scale.sh: unknown argument '$arg' (only --from-scratch)" >&2; exit 2 ;;
  esac
done
if [[ -z "${RESNET34:-}" && $from_scratch -eq 0 ]]; then
  echo "paper-scale.sh: RESNET34 is not set. The paper's backbone starts from ImageNet weights;" >&2
  echo "  set RESNET34=resnet34.safetensors (see the header of this script), or pass" >&2
  echo "  --from-scratch to train from random weights (not the paper's setting)." >&2
  exit 2
fi
if [[ -n "${RESNET34:-}" && ! -f "$RESNET34" ]]; then
  echo "paper-scale.sh: RESNET34=$RESNET34 is not a file" >&2
  exit 2
fi

OUT=${OUT:-runs/paper}
DEVICE=${DEVICE:-cuda:0}
SEED=${SEED:-0}
EPOCHS=${EPOCHS:-1000}
BATCH=${BATCH:-256}
METHODS=${METHODS:-"atloc pointloc concat fusionloc-ln fusionloc-bn"}
SITES=${SITES:-"set01 set02"}

cargo build --release --features cuda --quiet
BIN=target/release/fusionloc
pretrained=()
if [[ -n "${RESNET34:-}" ]]; then pretrained=(--pretrained-backbone "$RESNET34"); fi

mkdir -p "$OUT/data" "$OUT/models" "$OUT/results" "$OUT/plots"
for site in $SITES; do
  data="$OUT/data/$site"
  [[ -f "$data/site.toml" ]] || "$BIN" sim generate --site "$site" --seed "$SEED" --scale 1 --out "$data"
  case $site in set02) heads=2; layers=2 ;; *) heads=2; layers=6 ;; esac
  for method in $METHODS; do
    case $method in
      atloc)        args=(--variant atloc "${pretrained[@]}") ;;
      pointloc)     args=(--variant pointloc) ;;
      concat)       args=(--variant concat "${pretrained[@]}") ;;
      fusionloc-ln) args=(--variant fusionloc --norm ln "${pretrained[@]}") ;;
      fusionloc-bn) args=(--variant fusionloc --norm bn "${pretrained[@]}") ;;
      *) echo "unknown method $method" >&2; exit 2 ;;
    esac
    model="$OUT/models/$site-$method.safetensors"
    ckpt="$model.ckpt.safetensors"
    resume=()
    [[ -f "$ckpt" ]] && resume=(--resume "$ckpt")
    "$BIN" train --data "$data" "${args[@]}" "${resume[@]}" \
      --backbone resnet34 --image-size 256 --points 1024 \
      --d-img 256 --d-scan 256 --heads "$heads" --layers "$layers" \
      --epochs "$EPOCHS" --batch "$BATCH" --lr 1e-4 --weight-decay 1e-4 \
      --seed "$SEED" --eval-every 100 --workers 8 --device "$DEVICE" \
      --out "$model"
    "$BIN" eval --data "$data" --model "$model" --plots "$OUT/plots/$site-$method" \
      --json-out "$OUT/results/$site-$method.json" --device "$DEVICE" --batch 64
  done
done
