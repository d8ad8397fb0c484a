#!/usr/bin/env bash
# Re-creates the renderer pictures in docs/ (deterministic: same command, same bytes).
set -euo pipefail
cd "$(dirname "$0")/.."
h2r=scripts/h2r
$h2r render --out docs/render_default.png --mask docs/render_default_mask.png
$h2r render --out docs/render_variant.png --table table_fabric_grey --wall wall_noise_beige --floor floor_cork \
    --material cube=checker_red_white --material plate=brushed_metal
$h2r render --out docs/render_cluttered.png --seed 3 --table table_wood_dark --wall wall_fabric_green \
    --floor floor_marble --distractors 10
