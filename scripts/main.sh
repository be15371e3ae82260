#!/usr/bin/env bash
# The main job: set up .venv/ if needed, then run the reproduction example on the project's
# own embedded default data. Extra arguments go to the example script.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
bash scripts/setup_env.sh
# --quick (the README default, <= 10 minutes on 2 cores) unless the caller chose a mode
case " $* " in
  *" --tiny "* | *" --full "* | *" --quick "*) mode=() ;;
  *) mode=(--quick) ;;
esac
exec "$root/.venv/bin/python" examples/reproduce_ttp.py ${mode[@]+"${mode[@]}"} "$@"
