#!/usr/bin/env bash
# The project's one test command (README, .ci/run): installs what it needs, then runs
# lint + types + the test suite on the host, then the wheel in a fresh venv outside the checkout
# (tools/test-wheel.sh), then the vcan suite inside a small VM.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
if [ ! -x "$VENV/bin/python" ]; then python3 -m venv "$VENV"; fi
"$VENV/bin/python" -m pip install -q --disable-pip-version-check -e '.[test]'
export MPLBACKEND=Agg RERUN_ANALYTICS=0 RERUN_ANALYTICS_ENABLED=false
"$VENV/bin/ruff" check rmtc_hil tests tools
"$VENV/bin/mypy" rmtc_hil
"$VENV/bin/python" -m pytest -q "$@"

# --- the wheel, installed in a fresh venv outside the checkout (demo, simulate, bench --floor) ------
tools/test-wheel.sh

# --- vcan suite: tests/vcan on a real SocketCAN vcan0 inside a throw-away qemu VM ----------------
# (the host run above collects them and skips them with a reason). RMTC_REQUIRE_VCAN=1 turns a
# missing vcan0 into a failure, so the suite cannot be skipped silently. The VM installs its
# packages itself when run as root (CI); see tools/run-in-vcan-vm.sh. A developer without
# root/qemu may set RMTC_SKIP_VM=1 to skip this step (ignored when CI=true).
if [ "${RMTC_SKIP_VM:-0}" = 1 ] && [ "${CI:-}" != true ]; then
  echo "tools/test.sh: vcan suite NOT run (RMTC_SKIP_VM=1); CI runs it" >&2
  exit 0
fi
echo "tools/test.sh: vcan suite in a VM (tools/run-in-vcan-vm.sh)"
# One pytest process (each Python start costs seconds under emulation). The hypothesis plugin
# alone costs ~25 s in the guest; @given tests still work without it.
vm_rc=0
RMTC_REQUIRE_VCAN=1 timeout --foreground -k 10 900 tools/run-in-vcan-vm.sh \
  "$VENV/bin/python" -m pytest -q -p no:cacheprovider -p no:hypothesispytest --durations=8 -m vcan tests/vcan || vm_rc=$?
if [ "$vm_rc" != 0 ]; then
  case $vm_rc in
    124) why="timed out" ;;
    125) why="the VM could not run (see the message above)" ;;
    *) why="tests failed (pytest exit $vm_rc)" ;;
  esac
  echo "tools/test.sh: vcan suite FAILED: $why." >&2
  if [ "${CI:-}" != true ]; then
    echo "  Without root/qemu, RMTC_SKIP_VM=1 tools/test.sh skips this step (CI never does)." >&2
  fi
  exit "$vm_rc"
fi
