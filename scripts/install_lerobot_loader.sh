#!/usr/bin/env bash
# A venv of its own (.venv-lerobot, or $LEROBOT_VENV) holding lerobot-dataset, the standalone copy of
# LeRobot's dataset code (format v3.0, Python >= 3.10), so that tests/test_lerobot_export.py can load
# what `manyhands export lerobot` writes with LeRobot's own LeRobotDataset class.
#
# Why not in .venv: lerobot-dataset 0.4.4 pins opencv-python-headless<4.13, whose cv2 would replace
# the opencv-contrib-python manyhands needs, and numpy<2.3 (`lerobot` itself needs Python 3.12).
# Why torch 2.14.1 and not the CPU torch 2.13.0 of .venv: lerobot-dataset imports torchvision
# (undeclared), and the only torchvision wheels at hand (PyPI's) are CUDA builds: 0.28.0, the one for
# torch 2.13, fails to import against the CPU build ("operator torchvision::nms does not exist").
# torch 2.14.1 and torchvision 0.29.1 (CUDA builds, which run on the CPU) match each other.
# Decoding: torchvision has no video reader since 0.24, so LeRobotDataset decodes with torchcodec,
# which loads the system's FFmpeg libraries (Debian's FFmpeg 5.1 here).
# Idempotent: does nothing when the venv already loads a dataset's code. Needs root for apt-get.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${LEROBOT_VENV:-.venv-lerobot}"
PYTHON="${PYTHON:-python3}"
if "$VENV/bin/python" -c "import ledataset.datasets.lerobot_dataset, torchcodec.decoders" 2>/dev/null; then
    echo "lerobot-dataset loader: present in $VENV"
    exit 0
fi
if ! ldconfig -p 2>/dev/null | grep -q 'libavcodec\.so\.'; then
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq --no-install-recommends libavutil57 libavcodec59 libavformat59 libavdevice59 \
        libavfilter8 libswscale6 libswresample4 >/dev/null
fi
"$PYTHON" -m venv "$VENV"
"$VENV/bin/pip" install --quiet --upgrade pip
"$VENV/bin/pip" install --quiet "lerobot-dataset==0.4.4" "torch==2.14.1" "torchvision==0.29.1" "torchcodec==1.0.0"
"$VENV/bin/python" -c "import ledataset.datasets.lerobot_dataset, torchcodec.decoders"
echo "lerobot-dataset loader: installed in $VENV"
