#!/usr/bin/env bash
# Regenerate the LeRobot-written test fixtures (tests/fixtures/lerobot) with the real LeRobot: each folder's
# gen.py runs in a side venv, lerobot 0.4.4 for the v3.0 datasets and the ACT checkpoints, 0.3.3 (the last
# LeRobot that writes v2.1) for the v2.1 dataset. gen.py writes the files with LeRobot, reopens them with
# LeRobot and records what it read back (lerobot_readback.json / expected_output.safetensors); then
# tests/fixtures/gen/manifest.py records every file's bytes and sha256 in MANIFEST.json, which
# tests/fixtures/test_manifest.py checks the shipped files against.
#   usage: scripts/make-fixtures.sh [--out DIR]
#     (default)  regenerate in place, list the files whose bytes changed, rewrite MANIFEST.json
#     --out DIR  write a fresh tree into DIR (the shipped one untouched) and list how it differs
# The side venvs come from scripts/lerobot-venv.sh (built when missing) unless $CHI0_LEROBOT_PYTHON /
# $CHI0_LEROBOT033_PYTHON name them. With the same package versions the datasets reproduce byte for byte
# (mp4 with the same AV1 encoder build) and the ACT weights too; the ACT outputs LeRobot recorded
# (expected_output.safetensors) only to float32 rounding, as CPU kernels sum in a thread-dependent order,
# which `compare` reports as the largest difference.
set -eu
cd "$(dirname "$0")/.."
SHIPPED=tests/fixtures/lerobot
MANIFEST=tests/fixtures/gen/manifest.py
OUT=$SHIPPED
if [ "${1:-}" = "--out" ]; then OUT=${2:?"--out needs a folder"}; fi
py_for() {  # the python of the side venv for LeRobot version $1
  case "$1" in
    0.4.4) [ -n "${CHI0_LEROBOT_PYTHON:-}" ] && { echo "$CHI0_LEROBOT_PYTHON"; return; }
           bash scripts/lerobot-venv.sh >&2; echo "$PWD/.venv-lerobot/bin/python" ;;
    0.3.3) [ -n "${CHI0_LEROBOT033_PYTHON:-}" ] && { echo "$CHI0_LEROBOT033_PYTHON"; return; }
           bash scripts/lerobot-venv.sh --version 0.3.3 >&2; echo "$PWD/.venv-lerobot033/bin/python" ;;
    *) echo "make-fixtures: no side venv for lerobot $1" >&2; exit 2 ;;
  esac
}
PY044=$(py_for 0.4.4)
PY033=$(py_for 0.3.3)
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
[ "$OUT" = "$PWD/$SHIPPED" ] || cp "$SHIPPED/README.md" "$OUT/README.md"
"$PY044" "$MANIFEST" folders | while read -r folder version; do
  py=$PY044; [ "$version" = 0.3.3 ] && py=$PY033
  mkdir -p "$OUT/$folder"
  [ "$OUT" = "$PWD/$SHIPPED" ] || cp "$SHIPPED/$folder/gen.py" "$OUT/$folder/gen.py"
  echo "== $folder (lerobot $version: $py)"
  (cd "$OUT/$folder" && nice -n 5 "$py" gen.py)
done
if [ "$OUT" = "$PWD/$SHIPPED" ]; then
  echo "== against the previous MANIFEST.json (\"ok\": no file changed)"
  "$PY044" "$MANIFEST" check "$OUT" || true
  "$PY044" "$MANIFEST" write "$OUT"
else
  "$PY044" "$MANIFEST" write "$OUT"
  echo "== $OUT against the shipped $SHIPPED"
  "$PY044" "$MANIFEST" compare "$OUT" "$SHIPPED"
fi
