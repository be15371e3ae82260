#!/usr/bin/env bash
# The main job: set up .venv/ if needed, then run the reproduction example on the project's
# own embedded default data: its quick mode (<= 10 minutes on 2 cores) unless the arguments
# choose another (--tiny, --medium, --full). Extra arguments go to the example script.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
bash scripts/setup_env.sh
exec "$root/.venv/bin/python" examples/reproduce_ttp.py "$@"
