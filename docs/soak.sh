#!/usr/bin/env bash
# A soak with faults, as the README's soak figures were measured:
#   docs/soak.sh MINUTES [OUT_DIR] [docs/soak.py options: --period S --burst N --hog-per-core K --model M]
# Two engines (a paced looped replay of the demo; a live run on a JACK dummy server) beside `listen` and
# `view`, with receiver loss, malformed bursts, a CPU hog and a JACK restart every 5 minutes; the report
# is OUT_DIR/soak.json (printed too) with OUT_DIR/soak.png. Needs `make setup` and `make system-deps`.
set -euo pipefail
minutes=${1:?usage: docs/soak.sh MINUTES [OUT_DIR] [options]}
shift
cd "$(dirname "$0")/.."
exec .venv/bin/python docs/soak.py "$minutes" "$@"
