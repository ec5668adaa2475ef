#!/usr/bin/env bash
# CI: build the wheel, install it into a fresh virtual environment outside the checkout and run
# the installed `ulscal` from a folder outside the checkout: --version, every command's --help,
# the built-in data (jigs, head fixtures, scenes, MSIS scenes, devices, protocol table) and the
# chain sim scan → convert → report. Fails loudly on the first broken step.
#
#   .ci/wheel_smoke.sh            uses the project's .venv (./dev setup) to build the wheel
#   ULSCAL_SMOKE_KEEP=1 ...       keep the temporary folder (printed) for inspection
#
# The wheel is built from a copy of the files git knows (tracked, and untracked but not
# ignored), so a stale build/ or a file that git ignores cannot leak into the wheel. The fresh
# venv installs the dependencies from the registry, pinned to the versions in the project's
# .venv (a constraints file), so pip's cache usually serves them.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${ULSCAL_VENV:-$here/.venv}"
py="$venv/bin/python"
say() { printf '[wheel smoke %s] %s\n' "$(date -u +%T)" "$*" >&2; }
die() { say "FAILED: $*"; exit 1; }
[ -x "$py" ] || die "no $py: run ./dev setup first"

tmp="$(mktemp -d "${TMPDIR:-/tmp}/ulscal-wheel-smoke.XXXXXX")"
case "$tmp" in "$here"/*) die "temporary folder $tmp is inside the checkout" ;; esac
cleanup() { if [ "${ULSCAL_SMOKE_KEEP:-0}" = 1 ]; then say "kept $tmp"; else rm -rf "$tmp"; fi; }
trap cleanup EXIT
start=$SECONDS

# 1. the wheel, from the files git knows
say "copying the source tree"
mkdir -p "$tmp/src" "$tmp/wheel" "$tmp/work"
(cd "$here" && git ls-files -z --cached --others --exclude-standard \
    | while IFS= read -r -d '' f; do [ -e "$f" ] && printf '%s\0' "$f"; done \
    | tar --null -T - -cf -) | tar -xf - -C "$tmp/src"
say "building the wheel"
"$py" -m pip wheel -q --disable-pip-version-check --no-deps -w "$tmp/wheel" "$tmp/src" \
    2> >(grep -v "^WARNING: Location" >&2) || die "pip wheel"
whl=("$tmp"/wheel/ulscal-*.whl)
[ -f "${whl[0]}" ] || die "no wheel in $tmp/wheel"
say "built $(basename "${whl[0]}")"

# 2. what the wheel must hold: every top-level jig_models/*.json as ulscal/data/jig_models/, the
#    device profiles, the protocol table, the report templates, py.typed, __main__.py; nothing
#    outside ulscal/
"$py" - "${whl[0]}" "$here" <<'PY' || die "wheel contents"
import sys, zipfile
from pathlib import Path
names = set(zipfile.ZipFile(sys.argv[1]).namelist())
root = Path(sys.argv[2])
need = {f"ulscal/data/jig_models/{p.name}" for p in (root / "jig_models").glob("*.json")}
need |= {f"ulscal/data/devices/{p.name}" for p in (root / "ulscal/data/devices").glob("*.json")}
need |= {f"ulscal/io/templates/{p.name}" for p in (root / "ulscal/io/templates").iterdir() if p.is_file()}
need |= {"ulscal/protocol/messages.json", "ulscal/py.typed", "ulscal/__main__.py", "ulscal/cli/main.py"}
missing = sorted(need - names)
stray = sorted(n for n in names if not n.startswith(("ulscal/", "ulscal-")))
if missing or stray:
    sys.exit(f"wheel: missing {missing}; outside the package {stray}")
print(f"wheel holds {len(names)} files, {sum(n.startswith('ulscal/data/') for n in names)} data files", file=sys.stderr)
PY

# 3. a fresh venv outside the checkout, with the wheel and its dependencies
say "installing the wheel and its dependencies into a fresh venv"
base_py="$("$py" -c 'import sys; print(getattr(sys, "_base_executable", sys.executable))')"
"$base_py" -m venv "$tmp/venv" || die "python -m venv"
"$py" -m pip freeze --disable-pip-version-check --exclude-editable | grep -v '^ulscal' > "$tmp/constraints.txt" || true
"$tmp/venv/bin/python" -m pip install -q --disable-pip-version-check -c "$tmp/constraints.txt" "${whl[0]}" \
    2> >(grep -v "^WARNING: Location" >&2) || die "pip install of the wheel"
say "installed ($((SECONDS - start)) s so far)"
t_run=$SECONDS

# 4. the installed command, from a folder outside the checkout
cd "$tmp/work"
export PATH="$tmp/venv/bin:$PATH"
unset PYTHONPATH
hash -r
[ "$(command -v ulscal)" = "$tmp/venv/bin/ulscal" ] || die "ulscal on PATH is $(command -v ulscal)"
run() { say "\$ $*"; "$@" || die "exit $? from: $*"; }

run python -m ulscal --version
run ulscal --version
python - "$here" <<'PY' || die "the installed package is not the wheel's, or its data is not there"
import sys
from pathlib import Path
import ulscal
from ulscal.calib.head import FIXTURE_DIR, list_head_fixtures, load_head_fixture
from ulscal.jigs.models import JIG_DIR, list_jigs, load_jig
from ulscal.protocol.table import TABLE_PATH, load_table
from ulscal.scanner.device import DEVICE_DIR, list_devices, load_device
from ulscal.sim.msis import SCENE_DIR, list_msis_scenes, load_msis_scene
pkg = Path(ulscal.__file__).resolve().parent
checkout = Path(sys.argv[1]).resolve()
assert "site-packages" in pkg.parts and checkout not in pkg.parents, f"ulscal imported from {pkg}"
for what, d in [("JIG_DIR", JIG_DIR), ("FIXTURE_DIR", FIXTURE_DIR), ("SCENE_DIR", SCENE_DIR),
                ("DEVICE_DIR", DEVICE_DIR), ("TABLE_PATH", TABLE_PATH)]:
    assert pkg in Path(d).resolve().parents, f"{what} = {d} is outside the installed package {pkg}"
jigs, fixtures, scenes, devices = list_jigs(), list_head_fixtures(), list_msis_scenes(), list_devices()
assert "test_jig" in jigs and fixtures and scenes and devices, (jigs, fixtures, scenes, devices)
for n in jigs: load_jig(n)
for n in fixtures: load_head_fixture(n)
for n in scenes: load_msis_scene(n)
for n in devices: load_device(n)
load_table(TABLE_PATH)
shipped = {p.name for p in (checkout / "jig_models").glob("*.json")}
used = {f"{n}.json" for n in jigs} | {f"head_fixture_{n}.json" for n in fixtures} | {f"msis_{n}.json" for n in scenes}
assert shipped <= used, f"jig_models files no installed loader finds: {sorted(shipped - used)}"
print(f"installed data OK: {len(jigs)} jigs, {len(fixtures)} head fixtures, {len(scenes)} MSIS scenes, "
      f"{len(devices)} devices", file=sys.stderr)
PY

# every command's --help, enumerated from the parser
python - > "$tmp/commands.txt" <<'PY' || die "enumerating the commands"
import argparse
from ulscal.cli.main import build_parser
def walk(p, path):
    yield path
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sub in a.choices.items():
                yield from walk(sub, [*path, name])
for path in walk(build_parser(), []):
    print(" ".join(path))
PY
n=0
while read -r -a cmd; do
    "$tmp/venv/bin/ulscal" "${cmd[@]}" --help > "$tmp/help.txt" 2>&1 \
        || { cat "$tmp/help.txt" >&2; die "exit $? from: ulscal ${cmd[*]} --help"; }
    grep -q "^usage: ulscal" "$tmp/help.txt" || { cat "$tmp/help.txt" >&2; die "ulscal ${cmd[*]} --help: no usage line"; }
    n=$((n + 1))
done < "$tmp/commands.txt"
say "--help OK for $n commands (ulscal and every subcommand)"

# the chain: a small simulated scan of the test jig → cloud → jig report (a sector much smaller
# than ±20° leaves the jig's registration ambiguous: exit 2, which is right, but tests nothing)
run ulscal sim scan --scene test_jig --sector-deg -20 20 --step-deg 2 --out S
run python -c 'from ulscal.calib.calfile import write_calibration
from ulscal.scanner.device import load_device
from ulscal.sim.synthetic import true_calibration
write_calibration("cal.json", true_calibration(load_device("uls100")))'
run ulscal convert S --cal cal.json --out c.ply --no-progress
say "\$ ulscal report c.ply --jig test_jig --out R"
rc=0; ulscal report c.ply --jig test_jig --out R > report.txt 2>&1 || rc=$?
tail -n 5 report.txt >&2
case $rc in
    0|1) say "report exit $rc (0 pass, 1 fail: both fine for a 21-frame scan)" ;;
    *) cat report.txt >&2; die "ulscal report exit $rc (2 = bad input: the installed package is broken)" ;;
esac
[ -n "$(ls R)" ] || die "ulscal report wrote nothing into R"
[ -s R/report.html ] || die "ulscal report wrote no R/report.html (the report templates are package data)"
run ulscal sim msis --scene pool --revolutions 0.05 --out M
say "OK: wheel smoke passed (install $((t_run - start)) s, checks $((SECONDS - t_run)) s)"
