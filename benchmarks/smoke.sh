#!/usr/bin/env bash
# Every benchmark of run_all.sh at tiny sizes, into FOLDER (default /tmp/jaxtransfer_bench),
# then its summary: checks that the harness runs and renders. Its figures mean nothing,
# and it never writes to results/. About 15 minutes on a quiet 2-core machine (each
# script compiles at full cost; over an hour under a load of 10-20).
#   bash benchmarks/smoke.sh /tmp/bench
set -euo pipefail
cd "$(dirname "$0")/.."
export OPENBLAS_NUM_THREADS=1
PY=${PY:-.venv/bin/python}
OUT=${1:-/tmp/jaxtransfer_bench}
mkdir -p "$OUT"
$PY benchmarks/soa_rollout.py --faults 64 --episodes 2 --repeats 1 --out $OUT/soa_rollout.json
$PY benchmarks/stages_once.py --faults 8 --episodes 2 --repeats 1 --out $OUT/stages_once.json
$PY benchmarks/trig_variants.py --faults 8 --episodes 2 --repeats 1 --out $OUT/trig_variants.json
$PY benchmarks/numpy_sweep.py --system spring_mass --family rotation_scale_random \
    --faults 64 --preset paper --loop-faults 2 --out $OUT/numpy_sweep.json
$PY benchmarks/lqr_sweep.py --faults 64 --systems temperature,spring_mass --loop-faults 2 \
    --repeats 1 --workers-chunk 16 --devices-chunk 32 --scaling-faults 32 64 \
    --episode-scales 1 2 --memory-chunks 16 64 --skip workers --out $OUT/lqr_sweep.json
$PY benchmarks/lqr_sweep.py --faults 64 --systems temperature,spring_mass --workers-chunk 16 \
    --skip library,stages,devices,scaling,memory,strategies --out $OUT/lqr_sweep_workers.json
$PY benchmarks/compile_profile.py --systems temperature --strategies none --faults 8 \
    --out $OUT/compile_profile.json
$PY benchmarks/mpc_numpy.py --faults 4 --loop-faults 1 --repeats 1 --out $OUT/mpc_numpy.json
$PY benchmarks/mpc_profile.py --systems temperature --batch 4 --repeats 1 --out $OUT/mpc_profile.json
$PY benchmarks/mpc_throughput.py --faults 4 --numpy-faults 1 --repeats 1 \
    --out $OUT/mpc_throughput.json
$PY benchmarks/ppo_throughput.py --seeds 1 --budget-scale 0.02 --repeats 1 \
    --out $OUT/ppo_throughput.json
$PY benchmarks/ppo_peers.py --timesteps 4000 --seeds 1 --repeats 1 --brax-envs 1 \
    --no-probes --out $OUT/ppo_peers.json
$PY benchmarks/ppo_faults.py --faults 8 --chunk-size 4 --budget-scale 0.02 --repeats 1 \
    --rss-faults 4 8 --out $OUT/ppo_faults.json
$PY benchmarks/ppo_sb3.py --systems temperature --out $OUT/ppo_sb3.json
$PY benchmarks/ppo_rejax.py --repeats 1 --out $OUT/ppo_rejax.json
$PY benchmarks/summarize.py --dir $OUT > $OUT/benchmarks.md
echo "rendered $OUT/benchmarks.md"
