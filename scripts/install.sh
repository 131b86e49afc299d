#!/usr/bin/env bash
# Install cm3d and everything its tests need into the current Python environment.
#   bash scripts/install.sh            # project + dev/test extras + transformers + nuscenes-devkit
# Environment: PYTHON (default python3); TORCH_SPEC (default torch==2.13.0, a CPU build where a
# local wheel exists; on a GPU machine set e.g. TORCH_SPEC="torch==2.13.0" with your CUDA index).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
TORCH_SPEC=${TORCH_SPEC:-torch==2.13.0}
pip_install() { "$PY" -m pip install --disable-pip-version-check -q "$@"; }

echo "[cm3d install] $TORCH_SPEC"
pip_install "$TORCH_SPEC"
echo "[cm3d install] cm3d with extras dev, transformers, nuscenes"
pip_install -e ".[dev,transformers,nuscenes]"
# nuscenes-devkit 1.2.0 pins numpy<2, which OpenCV 4.14 cannot use; its evaluation code works on
# numpy 2, so it is installed without its pins (its real dependencies come with the extra above).
echo "[cm3d install] nuscenes-devkit 1.2.0 (--no-deps)"
pip_install --no-deps "nuscenes-devkit==1.2.0"
"$PY" -c "import cm3d_pipeline, torch, cv2, dagster, mcap, foxglove; print('[cm3d install] ok: torch', torch.__version__, '| opencv', cv2.__version__, '| dagster', dagster.__version__)"
