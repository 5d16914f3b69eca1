#!/usr/bin/env bash
# The scenes experiment (docs/data.md#built-in-scenes): the default model and the CNN U-Net, each trained on the
# classic scenes and on the randomised ones, each scored on the test split of every style: classic, random (the
# randomised training style) and heldout (never trained on), heldout-level (its scenes through a level camera) and
# heldout / random levelled by each scene's recorded tilt (--level); and the default on two one-factor variants of
# random (random-point: point lights only; random-level: a level camera, two seeds). RUNS=folder of the runs (default
# runs/scenes).
set -euo pipefail
cd "$(dirname "$0")/../../.."
R=${RUNS:-runs/scenes}
python train.py --xi-band medium --scenes classic --workdir "$R/default-classic" --no-progress
python train.py --xi-band medium --scenes random --workdir "$R/default-random" --no-progress
python train.py --xi-band medium --scenes random --seed 1 --workdir "$R/default-random-seed1" --no-progress
python train.py --xi-band medium --scenes random --steps 3000 --workdir "$R/default-random-3000" --no-progress
python train.py --xi-band medium --scenes random --steps 3000 --seed 1 --workdir "$R/default-random-3000-seed1" --no-progress
python train.py --xi-band medium --scenes random --steps 6000 --workdir "$R/default-random-6000" --no-progress
python train.py --xi-band medium --scenes random --panoramas 600 --steps 3000 --workdir "$R/default-random-600pano-3000" \
    --no-progress
python train.py --xi-band medium --scenes random-point --workdir "$R/default-random-point" --no-progress
python train.py --xi-band medium --scenes random-level --workdir "$R/default-random-level" --no-progress
python train.py --xi-band medium --scenes random-level --seed 1 --workdir "$R/default-random-level-seed1" --no-progress
python train.py --xi-band medium --augment flip-crescent --workdir "$R/default-classic-crescent" --no-progress
python train.py --xi-band medium --seed 1 --workdir "$R/default-classic-seed1" --no-progress
python train.py --xi-band medium --augment flip-crescent --seed 1 --workdir "$R/default-classic-crescent-seed1" --no-progress
python train.py --model cnn-unet --xi-band medium --scenes classic --init-from none --workdir "$R/cnn-classic" --no-progress
python train.py --model cnn-unet --xi-band medium --scenes random --init-from none --workdir "$R/cnn-random" --no-progress
X="--xi 0 0.3 0.6 0.9 1.0 --no-progress"
for run in default-random default-random-seed1 default-random-3000 default-random-3000-seed1 default-random-6000 \
    default-random-600pano-3000 default-classic default-classic-crescent default-classic-seed1 \
    default-classic-crescent-seed1 cnn-random cnn-classic; do
  for style in random heldout heldout-level classic; do
    python evaluate.py --workdir "$R/$run" --scenes "$style" $X
  done
done
for run in default-random-point default-random-level default-random-level-seed1; do  # the one-factor variants
  style=${run#default-}; style=${style%-seed1}
  for test in "$style" random heldout heldout-level classic; do
    python evaluate.py --workdir "$R/$run" --scenes "$test" $X
  done
done
# Levelled by each scene's recorded camera tilt (evaluate.py --level): into eval-<style>-levelled/
for run in default-classic default-classic-crescent default-classic-seed1 default-classic-crescent-seed1 \
    default-random-level default-random-level-seed1 cnn-classic default-random default-random-3000 default-random-3000-seed1 \
    default-random-6000 default-random-600pano-3000 cnn-random; do
  python evaluate.py --workdir "$R/$run" --scenes heldout --level $X
done
for run in default-classic default-classic-crescent default-classic-seed1 default-classic-crescent-seed1 \
    default-random-level; do
  python evaluate.py --workdir "$R/$run" --scenes random --level $X
done
python docs/results/scenes/table.py "$R" --out docs/results/scenes
