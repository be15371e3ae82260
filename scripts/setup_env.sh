#!/usr/bin/env bash
# Create or reuse the project's environment in .venv/ and install ttp into it (editable, with
# every extra: theseus, images, examples, dev, docs). Safe to run again: it does nothing when
# the environment is current.
#
# The order matters:
#   1. torch==2.13.0 first: the CPU build lies on local disk (seconds); any other release
#      downloads several GB of CUDA wheels.
#   2. SuiteSparse headers (Debian's libsuitesparse-dev) for scikit-sparse, which theseus-ai
#      requires; scikit-sparse 0.4.16 builds against numpy, scipy and cython already present,
#      so it is built with --no-build-isolation.
#   3. theseus-ai 0.2.3 is an sdist whose setup.py imports torch: --no-build-isolation.
#   4. ttp itself with its extras; everything above is already satisfied, so nothing is rebuilt.
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
venv="$root/.venv"
constraints="$root/requirements/constraints.txt"
python=${PYTHON:-python3.11}
command -v "$python" >/dev/null 2>&1 || python=python3

stamp="$venv/.ttp-setup-stamp"
want=$(cat pyproject.toml requirements/constraints.txt scripts/setup_env.sh | sha256sum | cut -d' ' -f1)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && "$venv/bin/python" -c "import ttp" 2>/dev/null; then
    exit 0
fi

start=$(date +%s)
log() { printf '[setup %3ds] %s\n' "$(( $(date +%s) - start ))" "$*"; }

if [ ! -x "$venv/bin/python" ]; then
    log "creating $venv"
    "$python" -m venv "$venv"
fi
# This machine's pip config names local indexes that need not exist; pip warns for each package.
pip_install() {
    "$venv/bin/python" -m pip --disable-pip-version-check -q install "$@" \
        2> >(grep -v "is ignored: it is neither a file nor a directory" >&2)
}
export PIP_CONSTRAINT="$constraints${PIP_CONSTRAINT:+ $PIP_CONSTRAINT}"

log "torch (local CPU build)"
pip_install "torch==2.13.0"

if [ ! -f /usr/include/suitesparse/cholmod.h ]; then
    log "SuiteSparse headers (apt: libsuitesparse-dev)"
    sudo_cmd=()
    [ "$(id -u)" -eq 0 ] || sudo_cmd=(sudo)
    "${sudo_cmd[@]}" apt-get update -qq
    DEBIAN_FRONTEND=noninteractive "${sudo_cmd[@]}" apt-get install -y -qq libsuitesparse-dev >/dev/null
fi

log "build requirements of scikit-sparse and theseus-ai"
pip_install numpy scipy cython setuptools wheel
log "scikit-sparse (against the SuiteSparse headers)"
pip_install --no-build-isolation scikit-sparse
log "theseus-ai (its setup.py imports torch)"
pip_install --no-build-isolation theseus-ai

log "ttp and all its extras (theseus, images, examples, dev, docs)"
pip_install --no-build-isolation -e ".[all]"

"$venv/bin/python" -c "import torch, theseus, kornia, trimesh, igl, ttp" \
    || { echo "setup: the environment does not import" >&2; exit 1; }
echo "$want" > "$stamp"
log "environment ready"
