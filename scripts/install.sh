#!/usr/bin/env bash
# Install cm3d and everything its tests need into the current Python environment.
#   bash scripts/install.sh            # project + dev/test extras + transformers + nuscenes-devkit
#                                      # + Debian chromium/chromium-driver for the browser test (tests/ui)
# Environment: PYTHON (default python3); TORCH_SPEC (default torch==2.13.0, a CPU build where a
# local wheel exists; on a GPU machine set e.g. TORCH_SPEC="torch==2.13.0" with your CUDA index);
# CM3D_SKIP_BROWSER=1 skips the apt-get install of chromium (needs root or sudo otherwise).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
TORCH_SPEC=${TORCH_SPEC:-torch==2.13.0}
pip_install() { "$PY" -m pip install --disable-pip-version-check -q "$@"; }

# The browser test drives headless Debian chromium through its chromedriver (Selenium, from the
# dev extra); browsers that download themselves (Playwright's) cannot be fetched here.
install_browser() {
    if [[ -x /usr/bin/chromium && -x /usr/bin/chromedriver ]] || [[ "${CM3D_SKIP_BROWSER:-0}" == 1 ]]; then
        return 0
    fi
    local sudo=""
    if [[ $(id -u) -ne 0 ]]; then
        command -v sudo >/dev/null || { echo "[cm3d install] not root and no sudo: skipping chromium chromium-driver (the browser test skips without them outside CI)" >&2; return 0; }
        sudo="sudo"
    fi
    echo "[cm3d install] chromium, chromium-driver (apt-get)"
    $sudo env DEBIAN_FRONTEND=noninteractive apt-get update -qq
    $sudo env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium chromium-driver >/dev/null
}
install_browser

echo "[cm3d install] $TORCH_SPEC"
pip_install "$TORCH_SPEC"
echo "[cm3d install] cm3d with extras dev, transformers, nuscenes"
pip_install -e ".[dev,transformers,nuscenes]"
# nuscenes-devkit 1.2.0 pins numpy<2, which OpenCV 4.14 cannot use; its evaluation code works on
# numpy 2, so it is installed without its pins (its real dependencies come with the extra above).
echo "[cm3d install] nuscenes-devkit 1.2.0 (--no-deps)"
pip_install --no-deps "nuscenes-devkit==1.2.0"
"$PY" -c "import cm3d_pipeline, torch, cv2, dagster, mcap, foxglove; print('[cm3d install] ok: torch', torch.__version__, '| opencv', cv2.__version__, '| dagster', dagster.__version__)"
