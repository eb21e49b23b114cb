#!/usr/bin/env bash
# Rewrite the end-to-end regression baselines (run on a quiet machine of the CI's type, then commit):
#   benchmarks/baseline/e2e_ratios.json                         ratio gates (test_e2e_speedup_ratio)
#   benchmarks/baseline/Linux-CPython-3.11-64bit/0001_*.json    pytest-benchmark run for --benchmark-compare
set -euo pipefail
cd "$(dirname "$0")/../.."
export SDL_VIDEODRIVER=offscreen PYTHONDONTWRITEBYTECODE=1
rm -f benchmarks/baseline/e2e_ratios.json
rm -rf benchmarks/baseline/*-CPython-*
TOKENBENCH_WRITE_BASELINE=1 .venv/bin/python -m pytest -p no:cacheprovider -q benchmarks/test_e2e_bench.py \
  --benchmark-storage=file://benchmarks/baseline --benchmark-save=baseline --benchmark-disable-gc
