#!/usr/bin/env bash
# The project's Python environment, .venv at the repository root, with the pinned packages of
# the named groups: `bash scripts/python-env.sh ray safety-gym` (ray: the pipeline's Ray executor;
# gym: Gymnasium for sim's environment bridge; safety-gym: Safety-Gymnasium, Gymnasium included).
#
# Idempotent: a group whose pins are installed as listed is left alone, so CI and users can call
# it before every use. The interpreter is Python 3.10: PYTHON if set, else python3.10 on PATH,
# else pyenv's newest 3.10.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
venv="$root/.venv"

usage() {
    echo "usage: bash scripts/python-env.sh GROUP..." >&2
    echo "groups: ray (the pipeline's Ray executor; scripts/requirements-ray.txt)" >&2
    echo "        gym (Gymnasium, for sim's environment bridge; scripts/requirements-gym.txt)" >&2
    echo "        safety-gym (Safety-Gymnasium 1.0.0 and Gymnasium; scripts/requirements-safety-gym.txt)" >&2
    exit 2
}
[ $# -ge 1 ] || usage
for group in "$@"; do
    [ -f "$root/scripts/requirements-$group.txt" ] || { echo "unknown group: $group" >&2; usage; }
done

find_python() {
    if [ -n "${PYTHON:-}" ]; then echo "$PYTHON"; return; fi
    # (pyenv's shims answer `command -v` for versions that are not selected: run it to be sure.)
    if python3.10 -c "" >/dev/null 2>&1; then command -v python3.10; return; fi
    local pyenv_root="${PYENV_ROOT:-$HOME/.pyenv}"
    local newest
    newest=$(ls -d "$pyenv_root"/versions/3.10.* 2>/dev/null | sort -V | tail -n 1 || true)
    if [ -n "$newest" ] && [ -x "$newest/bin/python3.10" ]; then echo "$newest/bin/python3.10"; return; fi
    echo "no Python 3.10 found: install it (e.g. pyenv install 3.10) or set PYTHON" >&2
    exit 1
}

if [ ! -x "$venv/bin/python" ]; then
    python=$(find_python)
    echo "creating $venv with $("$python" --version 2>&1)"
    "$python" -m venv "$venv"
fi

for group in "$@"; do
    pins="$root/scripts/requirements-$group.txt"
    stamp="$venv/.installed-$group"
    digest=$(sha256sum "$pins" | cut -d' ' -f1)
    if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$digest" ]; then
        echo "$group: installed ($venv)"
        continue
    fi
    echo "$group: installing the pins of $pins"
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check --no-deps -r "$pins"
    "$venv/bin/python" -m pip check >/dev/null
    echo "$digest" > "$stamp"
    echo "$group: installed ($venv)"
done
