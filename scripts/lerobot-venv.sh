#!/usr/bin/env bash
# Build an optional LeRobot side venv (Python 3.11).
#   0.4.4 (default, .venv-lerobot): the peer of chi0's interoperability tests and the LeRobot ACT loss hook;
#         it reads what `chi0 data` writes and loads the policies `chi0 merge` writes; it also writes the
#         v3.0 and ACT fixtures (scripts/make-fixtures.sh).
#   0.3.3 (.venv-lerobot033): the last LeRobot that writes dataset format v2.1; it writes the v2.1 fixture
#         and reads v2.1 back in tests that ask for it.
# They are side venvs, not extras, because LeRobot pins an older torch (0.4.4: <2.11, 0.3.3: <2.8): each is
# installed --no-deps beside the on-disk CPU torch 2.13.0 (a torchvision shim is applied at use, see
# chi0.arithmetic.lerobot_act), with only the dependencies LeRobot's dataset and policy code imports.
# Tests find them through $CHI0_LEROBOT_PYTHON / $CHI0_LEROBOT033_PYTHON or ./.venv-lerobot /
# ./.venv-lerobot033 and skip with a reason when absent. Idempotent: with LeRobot importable it finishes
# in a second.
#   usage: scripts/lerobot-venv.sh [--version 0.4.4|0.3.3] [VENV_DIR]
set -eu
cd "$(dirname "$0")/.."
VERSION=0.4.4
if [ "${1:-}" = "--version" ]; then VERSION=${2:?"--version needs 0.4.4 or 0.3.3"}; shift 2; fi
case "$VERSION" in
  0.4.4) V=${1:-.venv-lerobot}; CHI0_DEPS=1 ;;
  0.3.3) V=${1:-.venv-lerobot033}; CHI0_DEPS=0 ;;
  *) echo "lerobot-venv: unsupported --version $VERSION (expected 0.4.4 or 0.3.3)" >&2; exit 2 ;;
esac
PROBE="import importlib.metadata as m, lerobot; assert m.version('lerobot') == '$VERSION'"
[ "$CHI0_DEPS" = 1 ] && PROBE="$PROBE; import matplotlib, scipy, msgpack, websockets"
[ -x "$V/bin/python" ] && "$V/bin/python" -c "$PROBE" 2>/dev/null && { echo "ok: $V (lerobot $VERSION)"; exit 0; }
python3.11 -m venv "$V"
P="$V/bin/pip"
export PIP_DISABLE_PIP_VERSION_CHECK=1
"$P" install -q torch==2.13.0 numpy safetensors
"$P" install -q --no-deps "lerobot==$VERSION" torchvision==0.28.0 torchcodec==0.13.0
COMMON=('diffusers>=0.27.2,<0.36' 'huggingface-hub[hf-transfer]>=0.34.2,<0.36' 'einops>=0.8,<0.9'
  'opencv-python-headless>=4.9,<4.13' 'jsonlines>=4,<5' 'packaging>=24.2,<26' 'draccus==0.10.0'
  'deepdiff>=7.0.1,<9' 'imageio[ffmpeg]>=2.34,<3' 'termcolor>=2.4,<4' 'setuptools>=71,<81' 'pyserial>=3.5,<4')
if [ "$VERSION" = 0.4.4 ]; then
  "$P" install -q "${COMMON[@]}" 'datasets>=4,<5' 'accelerate>=1.10,<2' 'av>=15,<16' 'gymnasium>=1.1.1,<2'
  # chi0's own runtime dependencies, so chi0 (PYTHONPATH=src) runs inside this venv beside LeRobot.
  "$P" install -q 'matplotlib>=3.8' 'scipy>=1.11' 'msgpack>=1.0' 'websockets>=12'
else
  # LeRobot 0.3.3's own pins (datasets 3.x, gymnasium<1); its optional wandb, rerun-sdk, pynput, flask and
  # cmake are not needed to write or read datasets.
  "$P" install -q "${COMMON[@]}" 'datasets==3.6.0' 'av>=14.2,<16' 'gymnasium>=0.29.1,<1.0'
fi
command -v ffmpeg >/dev/null || { [ "$(id -u)" = 0 ] && apt-get install -y -q --no-install-recommends ffmpeg; } \
  || echo "lerobot-venv: LeRobot's video decoding wants ffmpeg (apt-get install ffmpeg)" >&2
"$V/bin/python" -c "$PROBE" || { echo "lerobot-venv: $V was built but lerobot $VERSION does not import" >&2; exit 1; }
echo "ok: $V (lerobot $VERSION)"
