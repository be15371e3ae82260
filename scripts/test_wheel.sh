#!/usr/bin/env bash
# Build ttp's wheel, install it into a clean virtual environment with the core dependencies
# only (no extras, no system packages) and run a smoke test from outside the source tree:
# what a user gets from `pip install ttp` in their own project. CI runs it after the tests.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
bash scripts/setup_env.sh
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
python=${PYTHON:-python3.11}
command -v "$python" >/dev/null 2>&1 || python=python3

echo "== wheel"
# Built from a copy, so that setuptools' build/ and egg-info never land in the source tree.
mkdir "$work/src"
cp -r pyproject.toml README.md LICENSE ttp "$work/src/"
find "$work/src" -name __pycache__ -prune -exec rm -rf {} +
"$root/.venv/bin/python" -m build --wheel --no-isolation --outdir "$work/dist" "$work/src" \
    >"$work/build.log" 2>&1 || { cat "$work/build.log"; exit 1; }
wheel=$(ls "$work"/dist/ttp-*.whl)
echo "built $(basename "$wheel")"

echo "== clean environment, core dependencies only"
"$python" -m venv "$work/venv"
pip_install() {
    "$work/venv/bin/python" -m pip --disable-pip-version-check -q install "$@" \
        2> >(grep -v "is ignored: it is neither a file nor a directory" >&2)
}
# torch 2.13.0 first: the CPU build on local disk (any other release downloads CUDA wheels).
PIP_CONSTRAINT="$root/requirements/constraints.txt" pip_install "torch==2.13.0"
PIP_CONSTRAINT="$root/requirements/constraints.txt" pip_install "$wheel"

echo "== smoke test from outside the source tree"
cd "$work"
"$work/venv/bin/python" "$root/scripts/wheel_smoke.py"
