#!/usr/bin/env bash
# Mutation testing of one module (or one package directory) with mutmut 3.
#
#   tools/mutation.sh MODULE_PATH [TEST_FILE...]
#   tools/mutation.sh --show MODULE_PATH [ID...]     # the last run's diffs (no ID: every survivor)
#   tools/mutation.sh rmtc_hil/core/safety.py
#   tools/mutation.sh rmtc_hil/core/protocol/cia402.py tests/test_protocol_cia402.py
#   tools/mutation.sh rmtc_hil/edge/drives            # every .py file under the directory
#
# Only MODULE_PATH is mutated; the tests run are TEST_FILE... or, without them, the module's
# default subset from the table below (fast files that exercise it directly). It prints
# killed / total, the score, and every mutant that was not killed by its mutmut id (their diffs:
# `tools/mutation.sh --show MODULE_PATH [ID...]`). Timeouts count as killed (the mutant made the
# tests hang, so it was detected) and are listed; "suspicious" and "no tests" count as not killed.
#
# Everything is written under one scratch directory, $MUTATION_DIR (default .mutation/ at the
# repository root, gitignored), in a folder per module ($MUTATION_DIR/core.safety/ for
# rmtc_hil/core/safety.py): a copy of the checkout (work/, so an edit made while it runs does not
# leak into the run; mutmut writes its mutants/ inside it), mutmut's log (run.log), every mutant's
# status (results.txt) and the summary (summary.txt). Each run starts from a fresh copy.
#
# mutmut runs ONE worker (--max-children 1, override with MUTATION_CHILDREN): the machines this
# runs on are shared. Needs mutmut >= 3.10 (pip install -e '.[mutation]') in $PYTHON, default
# $VENV/bin/python (VENV default .venv, as for tools/test.sh), else python3 on the PATH.
set -euo pipefail

usage() { sed -n '2,24p' "$0" | grep -v '^set ' | sed 's/^# \{0,1\}//'; exit 2; }
[ $# -ge 1 ] || usage
case "$1" in -h|--help) usage ;; esac

ROOT=$(cd "$(dirname "$0")/.." && pwd)
VENV=${VENV:-$ROOT/.venv}
if [ -z "${PYTHON:-}" ]; then
  if [ -x "$VENV/bin/python" ]; then PYTHON=$VENV/bin/python; else PYTHON=$(command -v python3); fi
fi
if ! "$PYTHON" -c 'import mutmut' 2>/dev/null; then
  echo "tools/mutation.sh: $PYTHON has no mutmut: pip install -e '.[mutation]', or set VENV= or PYTHON=" >&2
  exit 2
fi
MUTMUT=("$PYTHON" -m mutmut)
MUTATION_DIR=${MUTATION_DIR:-$ROOT/.mutation}
CHILDREN=${MUTATION_CHILDREN:-1}


SHOW=0
if [ "$1" = --show ]; then SHOW=1; shift; [ $# -ge 1 ] || usage; fi
MODULE=${1%/}
shift
[ -e "$ROOT/$MODULE" ] || { echo "tools/mutation.sh: no $MODULE under $ROOT" >&2; exit 2; }
case "$MODULE" in rmtc_hil/*) ;; *) echo "tools/mutation.sh: MODULE_PATH must be under rmtc_hil/" >&2; exit 2 ;; esac

# Default test subsets: the fast test files that exercise each module directly.
default_tests() {
  case "$1" in
    rmtc_hil/core/trajectory.py)   echo tests/test_trajectory.py ;;
    rmtc_hil/core/controllers.py)  echo tests/test_controllers.py ;;
    rmtc_hil/core/dual.py)         echo tests/test_dual.py ;;
    rmtc_hil/core/safety.py)       echo tests/test_safety.py ;;
    rmtc_hil/core/protocol/cia402.py) echo tests/test_protocol_cia402.py ;;
    rmtc_hil/core/protocol/odrive.py) echo tests/test_protocol_odrive.py tests/test_odrive_05.py ;;
    rmtc_hil/core/protocol/busload.py) echo tests/test_protocol_busload.py tests/test_drivers_data.py ;;
    rmtc_hil/core/protocol/can_errors.py) echo tests/test_protocol_can_errors.py tests/test_transport.py ;;
    rmtc_hil/core/protocol/scaling.py) echo tests/test_protocol_scaling.py tests/test_drivers_data.py ;;
    rmtc_hil/core/protocol*)       echo tests/test_protocol_cia402.py tests/test_protocol_odrive.py ;;
    rmtc_hil/edge/drives/cia402.py) echo tests/test_drives_cia402.py ;;
    rmtc_hil/edge/drives/odrive.py) echo tests/test_drives_odrive.py tests/test_odrive_05.py ;;
    rmtc_hil/edge/drives/base.py) echo tests/test_drives_base.py tests/test_drives_cia402.py tests/test_drives_odrive.py ;;
    rmtc_hil/edge/drives/factory.py) echo tests/test_drives_factory.py tests/test_drives_config.py ;;
    rmtc_hil/edge/drives*)         echo tests/test_drives_cia402.py tests/test_drives_odrive.py \
                                        tests/test_drives_config.py tests/test_drives_fakes.py ;;
    *) local stem; stem=$(basename "$1" .py)
       if [ -f "$ROOT/tests/test_$stem.py" ]; then echo "tests/test_$stem.py"; fi ;;
  esac
}
if [ $# -gt 0 ] && [ $SHOW = 0 ]; then TESTS=("$@"); else read -r -a TESTS <<<"$(default_tests "$MODULE")"; fi
[ ${#TESTS[@]} -gt 0 ] || { echo "tools/mutation.sh: no default tests for $MODULE; name the test files" >&2; exit 2; }
for t in "${TESTS[@]}"; do [ -f "$ROOT/$t" ] || { echo "tools/mutation.sh: no test file $t" >&2; exit 2; }; done

if [ -d "$ROOT/$MODULE" ]; then ONLY="$MODULE/*"; else ONLY="$MODULE"; fi
SLUG=$(echo "$MODULE" | sed 's#^rmtc_hil/##; s#\.py$##; s#/#.#g')
OUT=$MUTATION_DIR/$SLUG
WORK=$OUT/work
SUMMARY=$OUT/summary.txt

if [ $SHOW = 1 ]; then
  # the diffs of the last run's mutants: the IDs given, or every one not killed
  [ -f "$OUT/results.txt" ] || { echo "tools/mutation.sh: no run of $MODULE in $OUT" >&2; exit 2; }
  if [ $# -eq 0 ]; then
    mapfile -t ids < <(grep -v -E ': (killed|timeout)$' "$OUT/results.txt" | sed 's/^ *//; s/: [^:]*$//')
    set -- "${ids[@]}"
  fi
  cd "$WORK"
  for id in "$@"; do "${MUTMUT[@]}" show "$id"; echo; done
  exit 0
fi

# --- a fresh copy of the checkout: the package, its data (configs/ and drivers/, which
# rmtc_hil/configs and rmtc_hil/drivers link to), the tests and pyproject.toml -------------------
rm -rf "$OUT"
mkdir -p "$WORK"
for p in rmtc_hil configs drivers tests pyproject.toml; do
  cp -a "$ROOT/$p" "$WORK/"
done
find "$WORK" -name __pycache__ -type d -prune -exec rm -rf {} +

# mutmut's settings, appended to the copy's pyproject.toml (the checkout's stays untouched).
# mutmut walks rmtc_hil/ without following its two symlinks, so they are copied as directories.
"$PYTHON" - "$WORK/pyproject.toml" "$ONLY" "${TESTS[@]}" <<'EOF'
import json
import sys

path, only, tests = sys.argv[1], sys.argv[2], sys.argv[3:]
settings = {
    "source_paths": ["rmtc_hil"],
    "only_mutate": [only],
    "also_copy": ["configs", "drivers", "rmtc_hil/configs", "rmtc_hil/drivers"],
    "pytest_add_cli_args_test_selection": tests,
    # deterministic hypothesis examples, so a rerun gives the same score
    "pytest_add_cli_args": ["-q", "-p", "no:cacheprovider", "--hypothesis-seed=0"],
    "use_git_change_detection": False,
}
with open(path, "a", encoding="utf-8") as f:
    f.write("\n[tool.mutmut]\n")
    for key, value in settings.items():
        f.write(f"{key} = {json.dumps(value)}\n")
EOF

export MPLBACKEND=Agg RERUN_ANALYTICS=0 RERUN_ANALYTICS_ENABLED=false
echo "tools/mutation.sh: mutating $ONLY against ${TESTS[*]} (mutmut $("$PYTHON" -c 'import importlib.metadata as m; print(m.version("mutmut"))'), $CHILDREN worker; scratch $MUTATION_DIR)"
cd "$WORK"
"${MUTMUT[@]}" run --max-children "$CHILDREN" >"$OUT/run.log" 2>&1 || {
  rc=$?
  tail -n 40 "$OUT/run.log" >&2
  echo "tools/mutation.sh: mutmut run failed ($rc); full log $OUT/run.log" >&2
  exit "$rc"
}
"${MUTMUT[@]}" results --all true >"$OUT/results.txt"

"$PYTHON" - "$OUT/results.txt" "$MODULE" "${TESTS[*]}" <<'EOF' | tee "$SUMMARY"
import collections
import sys


def natural(key: str) -> tuple[str, int]:
    name, _, n = key.rpartition("__mutmut_")
    return name, int(n) if n.isdigit() else -1


results, module, tests = sys.argv[1], sys.argv[2], sys.argv[3]
status: dict[str, str] = {}
for line in open(results, encoding="utf-8"):
    key, sep, st = line.strip().rpartition(": ")
    if sep and "__mutmut_" in key:
        status[key] = st
counts = collections.Counter(status.values())
total = len(status)
if total == 0:
    sys.exit(f"tools/mutation.sh: no mutants found for {module}")
detected = counts["killed"] + counts["timeout"]
print(f"module   {module}")
print(f"tests    {tests}")
print(f"mutants  {total}")
print(f"killed   {detected} ({counts['killed']} by a failing test, {counts['timeout']} by a timeout)")
others = ", ".join(f"{k} {v}" for k, v in sorted(counts.items()) if k not in ("killed", "timeout"))
print(f"not killed {total - detected}" + (f" ({others})" if others else ""))
print(f"score    {detected}/{total} = {100.0 * detected / total:.1f} % killed")
for label in ("survived", "no tests", "suspicious", "segfault", "not checked", "skipped", "caught by type check"):
    keys = sorted((k for k, s in status.items() if s == label), key=natural)
    if keys:
        print(f"{label}:")
        for k in keys:
            print(f"  {k}")
timeouts = sorted((k for k, s in status.items() if s == "timeout"), key=natural)
if timeouts:
    print("timeout (counted as killed):")
    for k in timeouts:
        print(f"  {k}")
EOF
echo "tools/mutation.sh: summary in $SUMMARY; the survivors' diffs: tools/mutation.sh --show $MODULE [ID...]"
