#!/usr/bin/env bash
# Install on first use whatever this project needs, then print the path of
# its virtual environment. Idempotent: a second run checks and returns in
# about a second. Works on Debian 12 (DOLFINx 0.5.2) and 13 (DOLFINx 0.9).
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)

# Debian's DOLFINx stack, plots and progress bars, VTK (the tests read the
# field files back with its XML reader), and OpenBLAS: without it Debian's
# MUMPS runs on the reference BLAS, 14x slower on 3D factorisations.
packages="python3-dolfinx python3-petsc4py python3-mpi4py python3-h5py python3-scipy
python3-pytest python3-gmsh python3-matplotlib python3-tqdm python3-venv
python3-setuptools python3-vtk9 libopenblas0-pthread"
missing=()
for p in $packages; do
  dpkg-query -W -f='${db:Status-Status}' "$p" 2>/dev/null | grep -qx installed || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" -ne 0 ]; then
    echo "bootstrap: these Debian packages are missing and need root to install: ${missing[*]}" >&2
    exit 1
  fi
  echo "bootstrap: installing ${missing[*]} (first run only, a few minutes)" >&2
  export DEBIAN_FRONTEND=noninteractive
  log=/var/log/partitioned-bootstrap.log
  if ! { apt-get update -qq && apt-get install -y -qq -o Dpkg::Use-Pty=0 \
         --no-install-recommends "${missing[@]}"; } >"$log" 2>&1; then
    tail -n 30 "$log" >&2
    echo "bootstrap: apt-get failed (full log: $log)" >&2
    exit 1
  fi
fi

# One venv per interpreter version, so the same checkout can be used under
# Debian 12 and 13 without one release's venv breaking the other.
pyver=$(/usr/bin/python3 -c 'import sys; print("%d.%d" % sys.version_info[:2])')
venv="$root/.venv-py$pyver"
stamp="$venv/.installed"
if [ ! -x "$venv/bin/python" ] || [ ! -f "$stamp" ] || [ "$root/pyproject.toml" -nt "$stamp" ]; then
  echo "bootstrap: creating $venv" >&2
  /usr/bin/python3 -m venv --system-site-packages "$venv" >&2
  # --no-deps/--no-build-isolation: everything comes from Debian already.
  "$venv/bin/python" -m pip install -q --no-deps --no-build-isolation -e "$root" >&2
  touch "$stamp"
fi
echo "$venv"
