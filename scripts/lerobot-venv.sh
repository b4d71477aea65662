#!/usr/bin/env bash
# Build the optional LeRobot 0.4.4 side venv (Python 3.11) that chi0's interoperability tests and the
# LeRobot ACT loss hook use: LeRobot is the peer that reads what `chi0 data` writes and loads the
# policies `chi0 merge` writes. It is a side venv, not an extra, because lerobot pins torch<2.11:
# it is installed --no-deps beside the on-disk CPU torch 2.13.0 (a torchvision shim is applied at use,
# see chi0.arithmetic.lerobot_act). Tests find it through $CHI0_LEROBOT_PYTHON or ./.venv-lerobot and
# skip with a reason when it is absent. Idempotent: with LeRobot importable it finishes in a second.
#   usage: scripts/lerobot-venv.sh [VENV_DIR]      (default: .venv-lerobot)
set -eu
cd "$(dirname "$0")/.."
V=${1:-.venv-lerobot}
[ -x "$V/bin/python" ] && "$V/bin/python" -c "import lerobot, matplotlib, scipy, msgpack, websockets" 2>/dev/null \
  && { echo "ok: $V"; exit 0; }
python3.11 -m venv "$V"
P="$V/bin/pip"
export PIP_DISABLE_PIP_VERSION_CHECK=1
"$P" install -q torch==2.13.0 numpy safetensors
"$P" install -q --no-deps lerobot==0.4.4 torchvision==0.28.0 torchcodec==0.13.0
"$P" install -q 'datasets>=4,<5' 'diffusers>=0.27.2,<0.36' 'huggingface-hub[hf-transfer]>=0.34.2,<0.36' 'accelerate>=1.10,<2' \
  'einops>=0.8,<0.9' 'opencv-python-headless>=4.9,<4.13' 'av>=15,<16' 'jsonlines>=4,<5' 'packaging>=24.2,<26' 'draccus==0.10.0' \
  'gymnasium>=1.1.1,<2' 'deepdiff>=7.0.1,<9' 'imageio[ffmpeg]>=2.34,<3' 'termcolor>=2.4,<4' 'setuptools>=71,<81' 'pyserial>=3.5,<4'
# chi0's own runtime dependencies, so chi0 (PYTHONPATH=src) runs inside this venv beside LeRobot.
"$P" install -q 'matplotlib>=3.8' 'scipy>=1.11' 'msgpack>=1.0' 'websockets>=12'
command -v ffmpeg >/dev/null || { [ "$(id -u)" = 0 ] && apt-get install -y -q --no-install-recommends ffmpeg; } \
  || echo "lerobot-venv: LeRobot's video decoding wants ffmpeg (apt-get install ffmpeg)" >&2
echo "ok: $V"
