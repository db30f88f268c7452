#!/usr/bin/env bash
# Mutation testing with mutmut (3.x) over the numeric modules named in pyproject.toml [tool.mutmut]
# (only_mutate), against the fast oracle / property tests named there (pytest_add_cli_args_test_selection).
# Writes the score per module and every survivor into docs/mutation_testing.md (section "mutmut"); see that
# doc. Usage:
#   scripts/mutation_testing.sh                      # every configured module
#   scripts/mutation_testing.sh gageo.box_ops        # some modules (mutant-name prefixes)
#   JOBS=2 scripts/mutation_testing.sh               # parallel mutant runs (default 1: a shared machine)
#   REPORT_ONLY=1 scripts/mutation_testing.sh        # rewrite the doc from the last run's results
# mutmut copies src/ and tests/ into mutants/ (git-ignored) and keeps its results there, so a second run
# only re-tests what changed (mutated source or the tests of a survivor).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 HYPOTHESIS_NO_PLUGINS=1
unset PYTHONPATH  # the tests must import the mutated copy (mutants/src), never src/
if [ -z "${REPORT_ONLY:-}" ]; then
  patterns=()
  for module in "$@"; do patterns+=("${module}.*"); done
  started=$(date +%s)
  nice -n 10 "$VENV/bin/mutmut" run --max-children "${JOBS:-1}" "${patterns[@]}"
  echo "mutmut run: $(( $(date +%s) - started )) s"
fi
"$VENV/bin/mutmut" results --all true > mutants/results.txt
"$VENV/bin/python" scripts/mutation_report.py mutants/results.txt --doc docs/mutation_testing.md \
  --equivalent scripts/mutation_equivalent.txt "$@"
