#!/usr/bin/env bash
# Every benchmark figure of results/benchmarks.md, one after the other (they share the
# machine's cores, so never run two at once, and run on a quiet machine: figures taken
# above a load average of 1.5 are marked "loaded"), then the summary. About 4.5 hours on
# the 2-core development machine, most of it lqr_sweep.py (~70 min), mpc_numpy.py and
# ppo_sb3.py (SB3 trained on the paper's full budgets, ~45 min); each JSON records its
# own wall_s. Needs the extras:
#   .venv/bin/pip install -e ".[bench,brax,peers]"
# (without them the SB3, brax and rejax columns say "not installed").
# benchmarks/rollout_ceiling.py is kept for reference (jaxtransfer/_linalg.py cites it)
# and not run: soa_rollout.py is the ceiling now.
set -euo pipefail
cd "$(dirname "$0")/.."
export OPENBLAS_NUM_THREADS=1
PY=${PY:-.venv/bin/python}
OUT=results/benchmarks
# Issue 11, target 1: the library's rollout against hand-written structure-of-arrays ones.
$PY benchmarks/soa_rollout.py --faults 4096 --episodes 10 --repeats 5 --out $OUT/soa_rollout.json
# What computing each vector-field evaluation once buys the rollouts (STAGES_ONCE_FROM).
$PY benchmarks/stages_once.py --out $OUT/stages_once.json
# What a float32 sin/cos would buy the pendulum's and cart-pole's rollouts.
$PY benchmarks/trig_variants.py --out $OUT/trig_variants.json
# The issue's NumPy reference (the spring, paper preset, 4096 rotation faults).
$PY benchmarks/numpy_sweep.py --system spring_mass --family rotation_scale_random \
    --faults 4096 --preset paper --out $OUT/numpy_sweep.json
# Targets 2-4, scaling and memory of the LQR sweep; then target 6 (the
# workers section) alone, so that it can be rerun alone.
$PY benchmarks/lqr_sweep.py --faults 4096 --skip workers,strategies --out $OUT/lqr_sweep.json
$PY benchmarks/lqr_sweep.py --faults 4096 \
    --skip library,stages,devices,scaling,memory,strategies --out $OUT/lqr_sweep_workers.json
# Issue 12's cost at the defaults (lqr_sweep.py's strategies section, run apart), and
# with the forecast of 5 and 10 states (docs/safety.md, "The forecast's
# cost"), as results/sweeps/rerun_strategies.sh sections 8 and 9 run it.
$PY benchmarks/lqr_sweep.py --faults 4096 --skip library,stages,workers,devices,scaling,memory \
    --out $OUT/lqr_sweep_strategies_default.json
for K in 5 10; do
    $PY benchmarks/lqr_sweep.py --faults 4096 \
        --skip library,stages,workers,devices,scaling,memory \
        --strategy-flags "--buffer-episodes 1 --states-per-fault true --forecast-episodes $K" \
        --out $OUT/lqr_sweep_strategies_forecast$K.json
done
# Issue 44: the default sweep from a fresh clone, cold and warm; what the LAPACK guard
# costs (and the hang without it); the test suite's time and its compile share; the
# LQR sweep of 4 systems x 4096 faults, --strategy none, against NumPy.
git clone -q . "${TMPDIR:-/tmp}/jaxtransfer-fresh-clone"
$PY benchmarks/default_sweep.py --source "${TMPDIR:-/tmp}/jaxtransfer-fresh-clone" \
    --out $OUT/default_sweep.json
rm -rf "${TMPDIR:-/tmp}/jaxtransfer-fresh-clone"
$PY benchmarks/lapack_inline.py --timeout 60 --out $OUT/lapack_inline.json
$PY benchmarks/suite_profile.py --out $OUT/suite_profile.json
$PY benchmarks/lqr_sweep.py --faults 4096 \
    --skip stages,workers,devices,scaling,memory,strategies --out $OUT/lqr_sweep_none.json
# Context, tracing, XLA compile and HLO size of every system's LQR chunk program at
# the default chunk size, with and without the strategies; the while loops and
# source lines that make the pendulum's HLO.
$PY benchmarks/compile_profile.py --systems temperature spring_mass pendulum cartpole \
    spacecraft --strategies none all --faults 512 --out $OUT/compile_profile.json
$PY benchmarks/hlo_anatomy.py --system pendulum --strategy all \
    --out $OUT/hlo_anatomy_pendulum.json
# Issue 12: each strategy's own cost per chunk, with the forecast of five states.
$PY benchmarks/compile_profile.py --faults 256 \
    --strategies none plain executed nonlinear ce refined all \
    --config '{"buffer_episodes": 1, "states_per_fault": true, "forecast_episodes": 5}' \
    --out $OUT/compile_profile_forecast5.json
# Target 5, and MPC against the per-fault finite-difference loop.
$PY benchmarks/mpc_numpy.py --faults 4096 --out $OUT/mpc_numpy.json
$PY benchmarks/mpc_throughput.py --faults 4096 --repeats 1 --out $OUT/mpc_throughput.json
# PPO throughput, and targets 7-10.
$PY benchmarks/ppo_throughput.py --system temperature --seeds 1 5 --budget-scale 0.25 \
    --out $OUT/ppo_throughput.json
$PY benchmarks/ppo_peers.py --system temperature --timesteps 20000 --brax-envs 1 50 \
    --out $OUT/ppo_peers.json
$PY benchmarks/ppo_faults.py --system spring_mass --faults 1024 --chunk-size 256 \
    --rss-faults 64 256 --out $OUT/ppo_faults.json
$PY benchmarks/ppo_sb3.py --systems temperature spring_mass pendulum cartpole \
    --out $OUT/ppo_sb3.json
$PY benchmarks/ppo_rejax.py --out $OUT/ppo_rejax.json
# Issue 12: the structured fault fit under sensor noise (accuracy, not speed;
# docs/safety_noise.md quotes it).
$PY benchmarks/structured_fit_noise.py --faults 256 --out $OUT/structured_fit_noise.json
$PY benchmarks/summarize.py --dir $OUT > results/benchmarks.md
