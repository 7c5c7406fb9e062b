#!/usr/bin/env bash
# One-command set-up for dimwam on a fresh Debian/Ubuntu machine (README "Set up").
# - EGL/OSMesa libraries for headless MuJoCo rendering (docs/design.md, "Tasks"), when run as root or with sudo;
# - the CPU build of PyTorch unless a torch is already installed (GPU users install their own first);
# - dimwam with its test extras;
# - opencv-python-headless last: robosuite pulls opencv-python, and both install `cv2` (docs/design.md, "Tasks").
set -euo pipefail
cd "$(dirname "$0")"
PY=${PYTHON:-python3}

apt_pkgs="libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 libosmesa6"
if command -v apt-get >/dev/null 2>&1; then
  missing=$(dpkg-query -W -f='${Status} ${Package}\n' $apt_pkgs 2>/dev/null | grep -vc "install ok installed" || true)
  if ! dpkg-query -W $apt_pkgs >/dev/null 2>&1 || [ "$missing" != "0" ]; then
    SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"
    $SUDO apt-get update -qq && $SUDO apt-get install -y -qq $apt_pkgs >/dev/null
  fi
fi

if ! $PY -c "import torch" >/dev/null 2>&1; then
  $PY -m pip install -q torch==2.13.0
fi
$PY -m pip install -q -e ".[test]"
$PY -m pip uninstall -q -y opencv-python >/dev/null 2>&1 || true
$PY -m pip install -q --force-reinstall --no-deps "opencv-python-headless==$($PY -c 'import importlib.metadata as m; print(m.version("opencv-python-headless"))')"
echo "dimwam installed: $($PY -c 'import torch, robosuite, mujoco; print(f"torch {torch.__version__}, robosuite {robosuite.__version__}, mujoco {mujoco.__version__}")' 2>/dev/null | tail -n 1)"
