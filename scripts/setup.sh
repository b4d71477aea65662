#!/usr/bin/env bash
# Create or refresh .venv for chi0. Idempotent: with nothing to do it finishes in seconds.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3.11}
VENV=.venv
STAMP=$VENV/.chi0-setup-stamp
TORCH_VERSION=2.13.0
APT_PKGS=(libegl1 libgl1-mesa-dri libosmesa6)

# 1. Debian libraries for headless MuJoCo rendering (EGL, with OSMesa as fallback).
missing=()
for pkg in "${APT_PKGS[@]}"; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
if ((${#missing[@]})); then
  if [[ $(id -u) == 0 ]] && command -v apt-get >/dev/null; then
    echo "setup: installing ${missing[*]} for headless rendering"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
  else
    echo "setup: headless MuJoCo rendering needs: sudo apt-get install ${missing[*]}" >&2
  fi
fi

# 2. The virtualenv.
if [[ ! -x $VENV/bin/python ]]; then
  command -v "$PY" >/dev/null || { echo "setup: $PY not found; set PYTHON=/path/to/python3.11+" >&2; exit 1; }
  echo "setup: creating $VENV with $PY"
  "$PY" -m venv "$VENV"
fi

# 3. Packages, only when pyproject.toml or this script changed since the last good run.
want=$(cat pyproject.toml scripts/setup.sh | sha256sum | cut -d' ' -f1)
if [[ -f $STAMP && $(cat "$STAMP") == "$want" ]] && $VENV/bin/python -c "import chi0, torch" 2>/dev/null; then
  exit 0
fi
export PIP_DISABLE_PIP_VERSION_CHECK=1
# torch first and pinned: an unpinned torch pulled in by a dependency would fetch a CUDA build.
if ! $VENV/bin/python -c "import torch, sys; sys.exit(torch.__version__.split('+')[0] != '$TORCH_VERSION')" 2>/dev/null; then
  echo "setup: installing torch==$TORCH_VERSION"
  $VENV/bin/pip install -q "torch==$TORCH_VERSION"
fi
echo "setup: installing chi0[sim,view,dev,ray,piper,jax]"
# ray and piper are optional for users (`pip install 'chi0[ray]'` for --backend ray, 'chi0[piper]' for Piper arms);
# the dev setup has them so their tests run (Ray on a local instance, Piper against the fake firmware).
$VENV/bin/pip install -q -e '.[sim,view,dev,ray,piper,jax]' "torch==$TORCH_VERSION"
# openpi-client pins numpy<2 but works with numpy 2; install it beside its other requirements.
$VENV/bin/pip install -q --no-deps "openpi-client==0.1.2"
echo "$want" > "$STAMP"
echo "setup: done"
