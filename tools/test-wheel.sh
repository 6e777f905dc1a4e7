#!/usr/bin/env bash
# The wheel as a user gets it: build it, install it in a fresh venv outside the checkout, and run
# the commands a new user runs first, from a directory with no configs/ or drivers/ in it:
#   rmtc-hil demo, rmtc-hil simulate paper/case3, rmtc-hil bench --seconds 3 --floor,
#   rmtc-hil configs list / show.
# Any error (a non-zero exit, "error" on stderr, a traceback, the package imported from the
# checkout instead of the venv) fails the step. Used by tools/test.sh (and so by .ci/run).
set -euo pipefail
cd "$(dirname "$0")/.."
REPO=$PWD
PY=${PYTHON:-python3}
WORK=$(mktemp -d /tmp/rmtc-wheel.XXXXXX)
trap 'rm -rf "$WORK"' EXIT

"$PY" -m venv "$WORK/build-env"
quiet_pip() { "$@" 2> >(grep -v 'is ignored: it is neither a file nor a directory' >&2); }
quiet_pip "$WORK/build-env/bin/python" -m pip install -q --disable-pip-version-check build
"$WORK/build-env/bin/python" -m build -q --wheel --outdir "$WORK/dist" "$REPO" >"$WORK/build.log" 2>&1 \
  || { cat "$WORK/build.log" >&2; echo "tools/test-wheel.sh: the wheel did not build" >&2; exit 1; }
WHEEL=$(ls "$WORK"/dist/rmtc_hil-*.whl)
echo "tools/test-wheel.sh: built $(basename "$WHEEL")"

"$PY" -m venv "$WORK/venv"
quiet_pip "$WORK/venv/bin/python" -m pip install -q --disable-pip-version-check "$WHEEL"

mkdir "$WORK/user" && cd "$WORK/user"   # nothing of the checkout here
export MPLBACKEND=Agg RERUN_ANALYTICS=0 RERUN_ANALYTICS_ENABLED=false
where=$("$WORK/venv/bin/python" -c 'import rmtc_hil; print(rmtc_hil.__file__)')
case $where in
  "$WORK"/venv/*) ;;
  *) echo "tools/test-wheel.sh: rmtc_hil imported from $where, not from the wheel's venv" >&2; exit 1 ;;
esac

run() {  # run a command; fail on a non-zero exit, a traceback or an error line
  local name=$1; shift
  if ! "$@" >"$WORK/$name.out" 2>"$WORK/$name.err"; then
    cat "$WORK/$name.out" "$WORK/$name.err" >&2
    echo "tools/test-wheel.sh: FAILED: $*" >&2; exit 1
  fi
  if grep -qE 'Traceback|: error:|[A-Za-z]Error\b|WARNING' "$WORK/$name.err"; then
    cat "$WORK/$name.err" >&2
    echo "tools/test-wheel.sh: FAILED (error output): $*" >&2; exit 1
  fi
  echo "tools/test-wheel.sh: ok: ${*#"$WORK"/venv/bin/}"
}
BIN=$WORK/venv/bin
run demo "$BIN/rmtc-hil" demo
grep -h "^demo: " "$WORK/demo.err" "$WORK/demo.out" | grep "4 settled, 0 faults" \
  || { cat "$WORK/demo.err" >&2; echo "tools/test-wheel.sh: demo did not settle its moves" >&2; exit 1; }
run simulate "$BIN/rmtc-hil" simulate paper/case3 --json
"$BIN/python" -c 'import json,sys; d=json.load(open(sys.argv[1])); assert d["settle_time_s"] < 0.36, d' "$WORK/simulate.out"
run bench "$BIN/rmtc-hil" bench --seconds 3 --floor --json
"$BIN/python" - "$WORK/bench.out" <<'PY'
import json, sys
d = json.load(open(sys.argv[1]))
floor = d.get("floor")
assert isinstance(floor, dict) and "error" not in floor, floor
assert d["cycles"] > 0, d
PY
run configs-list "$BIN/rmtc-hil" configs list
grep -q '^paper/case3 ' "$WORK/configs-list.out" || { echo "tools/test-wheel.sh: configs list lacks paper/case3" >&2; exit 1; }
run configs-show "$BIN/rmtc-hil" configs show demo
cmp -s "$WORK/configs-show.out" "$REPO/configs/demo.yaml" \
  || { echo "tools/test-wheel.sh: configs show demo differs from configs/demo.yaml" >&2; exit 1; }
[ -z "$(ls -A "$WORK/user")" ] || { ls -la "$WORK/user" >&2; echo "tools/test-wheel.sh: a command wrote files nobody asked for" >&2; exit 1; }
echo "tools/test-wheel.sh: the wheel works outside the checkout"
