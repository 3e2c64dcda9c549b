#!/usr/bin/env bash
# Set up .venv (first run only) and run the main job.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$repo/scripts/setup_env.sh"
exec "$repo/.venv/bin/python" -m lyap_monitor.nodes.demo "$@"
