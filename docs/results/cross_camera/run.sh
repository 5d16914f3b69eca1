#!/usr/bin/env bash
# Zero-shot across real cameras (docs/lenses.md#zero-shot-across-real-cameras): render the built-in scenes through
# each camera's published calibration, train each model through KITTI-360 image_02, score it through every camera,
# then the probe of WoodScape FV's loss. ROOT=folder of the folders and runs (default runs/cross_camera).
set -euo pipefail
cd "$(dirname "$0")/../../.."
R=${ROOT:-runs/cross_camera}
python -m darswin_jax.experiments.cross_camera --root "$R" --out docs/results/cross_camera --no-progress
python docs/results/cross_camera/cut_probe.py "$R"/darswin-unet-kitti360-02 "$R"/swin-unet-kitti360-02 \
  "$R"/cnn-unet-kitti360-02 --root "$R" > docs/results/cross_camera/cut_probe.txt
