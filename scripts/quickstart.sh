#!/usr/bin/env bash
# One-command set-up for a fresh machine (Python 3.11 + pip): creates .venv, installs torch first,
# then tokenbench, then runs the main job or the tests.
#
#   bash scripts/quickstart.sh run    # set up, then: tokenbench run --reducers all --budget 120
#   bash scripts/quickstart.sh test   # set up, then: the test suite (pytest)
#   bash scripts/quickstart.sh setup  # set up only
#
# torch is installed before the package so pip never picks a build by itself:
#   TOKENBENCH_TORCH   pip arguments for torch (default: "torch==2.13.0", the CPU wheel).
#                      GPU: TOKENBENCH_TORCH="torch --index-url https://download.pytorch.org/whl/cu124"
#   TOKENBENCH_VENV    where the virtual environment lives (default: .venv)
#   PYTHON             the interpreter to build it with (default: python3.11, else python3)
set -euo pipefail
cd "$(dirname "$0")/.."

mode="${1:-setup}"; shift || true
venv="${TOKENBENCH_VENV:-.venv}"
torch_spec="${TOKENBENCH_TORCH:-torch==2.13.0}"
python="${PYTHON:-$(command -v python3.11 || command -v python3)}"

if [ ! -x "$venv/bin/python" ]; then
  "$python" -m venv "$venv"
fi
pip=("$venv/bin/python" -m pip --disable-pip-version-check -q)
if ! "$venv/bin/python" -c "import torch" 2>/dev/null; then
  # shellcheck disable=SC2086
  "${pip[@]}" install $torch_spec
fi
# The tests include the Ray executor's (issue 7), so the test set-up installs the optional ray extra.
extras="test"
[ "$mode" = "test" ] && extras="test,ray"
"${pip[@]}" install -e ".[$extras]"

export SDL_VIDEODRIVER=offscreen
case "$mode" in
  setup) echo "tokenbench is set up in $venv" ;;
  run)   exec "$venv/bin/tokenbench" run --reducers all --budget 120 "$@" ;;
  test)  exec "$venv/bin/python" -m pytest "$@" ;;
  *)     echo "usage: $0 run|test|setup [extra args]" >&2; exit 2 ;;
esac
