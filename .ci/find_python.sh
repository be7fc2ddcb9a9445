#!/usr/bin/env bash
# Print the path of a Python >= 3.12 interpreter: $PYTHON, then python3.13/python3.12 on PATH,
# then pyenv-installed versions, then python3.
set -u
ok() { "$1" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' 2>/dev/null; }
cands=()
[ -n "${PYTHON:-}" ] && cands+=("$PYTHON")
for v in python3.12 python3.13 python3.14; do p=$(command -v "$v" 2>/dev/null) && cands+=("$p"); done
for d in "${PYENV_ROOT:-$HOME/.pyenv}"/versions/3.12* "${PYENV_ROOT:-$HOME/.pyenv}"/versions/3.13*; do
  [ -x "$d/bin/python" ] && cands+=("$d/bin/python")
done
p=$(command -v python3 2>/dev/null) && cands+=("$p")
for c in "${cands[@]}"; do
  if ok "$c"; then echo "$c"; exit 0; fi
done
echo "no Python >= 3.12 found (set PYTHON=/path/to/python3.12)" >&2
exit 1
