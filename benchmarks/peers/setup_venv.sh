#!/usr/bin/env bash
# The benchmark-only environment for benchmarks/vs_acados.py: acados (the comma-deps-acados
# wheel) and do-mpc, never dependencies of drake-arm. It sees drake-arm's own packages
# (pydrake, numpy) through a .pth file; its own pip casadi (the version drake-arm uses)
# wins over both the main venv's and the slim casadi the acados wheel vendors.
#
#   benchmarks/peers/setup_venv.sh [VENV] [MAIN_VENV]
#
# VENV defaults to benchmarks/.bench-venv (gitignored), MAIN_VENV to the venv whose
# python runs drake-arm (default: .venv of the repository, else /work/main/.venv).
set -euo pipefail
here="$(cd "$(dirname "$0")/../.." && pwd)"
venv="${1:-$here/benchmarks/.bench-venv}"
main="${2:-}"
if [ -z "$main" ]; then
  if [ -x "$here/.venv/bin/python" ]; then main="$here/.venv"; else main=/work/main/.venv; fi
fi
base="$("$main/bin/python" -c 'import sys; print(sys._base_executable)')"
casadi_version="$("$main/bin/python" -c 'import casadi; print(casadi.__version__)')"
"$base" -m venv "$venv"
site="$("$venv/bin/python" -c 'import site; print(site.getsitepackages()[0])')"
"$main/bin/python" -c 'import site; print(site.getsitepackages()[0])' > "$site/drake_arm_env.pth"
"$venv/bin/pip" install -q --upgrade pip
"$venv/bin/pip" install -q "comma-deps-acados" "do-mpc==5.1.2"
# The acados wheel vendors a slim casadi 3.6.7 (no solver plugins) as site-packages/casadi:
# remove it and install pip's casadi (acados' code generation, do-mpc's IPOPT and
# drake-arm's backends need the plugins; the same version as drake-arm's venv).
rm -rf "$site/casadi"
"$venv/bin/pip" install -q --force-reinstall --no-deps "casadi==$casadi_version"
"$venv/bin/python" -c 'import casadi, acados, do_mpc; print("casadi", casadi.__version__, casadi.__file__, casadi.has_conic("daqp")); print("acados", acados.DIR); print("do_mpc", do_mpc.__version__)'
echo "ready: $venv/bin/python benchmarks/vs_acados.py"
