#!/usr/bin/env bash
# Run the default scene end to end (installs what is missing on first use).
# Any arguments replace the default: ./run.sh check configs/spinal_segment.toml
set -euo pipefail
root=$(cd "$(dirname "$0")" && pwd)
venv=$("$root/scripts/bootstrap.sh")
cd "$root"
if [ $# -eq 0 ]; then set -- run configs/cns.toml; fi
exec "$venv/bin/partitioned" "$@"
