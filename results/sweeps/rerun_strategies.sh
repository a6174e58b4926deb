#!/usr/bin/env bash
# Reruns every committed sweep that evaluates the safe-adaptation strategies, at the
# current STRATEGIES_VERSION (docs/safety.md), in the order their inputs need: the
# seed-1 tuning sweeps, the gate tuned on them, the seed-0 evaluation sweeps under that
# gate, then the buffer study; then the sweeps the strategies had not run on: the
# spacecraft's actuator faults (LQR), PPO and MPC. Each command is its folder's README
# command; chunks resume and a finished sweep is not recomputed (its summary.json
# records its fingerprint), so rerunning this script after a kill continues where it
# stopped (commit the unfinished sweep's chunk folder with `git add -f` if a session
# may end first). Steps 1-4 take about 1.5 h on the 2-core development machine (step 3
# took 27 min and step 4 10 min at commit 9412ada, sharing the cores with the tests);
# step 5 more: 30 min for the spacecraft's three strategy sweeps (8.5, 7 and 12 min at
# commit 4912304, in pinned workers), 2 h for PPO's and
# 80 min for MPC's (1024 faults a cell there). Steps 6 and 7 (each fault with its own
# states; the paper preset) take about 20 min and 15 min, steps 8 and 9 (5 and 10
# forecast states) about 6 min each at commit 496cef1, step 10 (the spacecraft with
# its own states) 14 min and step 11 (the same design under noise) 16 min at 4912304.
# `DRY=echo bash results/sweeps/rerun_strategies.sh` prints the commands instead, each
# gate read from its committed tuning.json; tests/test_rerun_script.py checks that
# every sweep command it prints has the settings of its folder's README command, and
# every buffer study its README's command. Not
# covered: the LQR pairs of rotation_scale_random, whose folder also holds MPC sweeps
# (rerun them as its README says). `--system all`
# in the older READMEs meant these four systems; it now includes the spacecraft.
set -euo pipefail
cd "$(dirname "$0")/../.."
export OPENBLAS_NUM_THREADS=1
BIN=${BIN:-.venv/bin}
DRY=${DRY:-}
S=results/sweeps
# The tuning sweeps' own gate does not matter (tune_gate re-gates them offline); it is
# fixed here so that they do not depend on SweepConfig's defaults, which it tunes.
LQR=(--controller lqr --faults 1024 --seed 1 --gate-margin 0.0 --forecast-width 0.95)
TWO=spring_mass,pendulum
ALL=temperature,spring_mass,pendulum,cartpole

sweep() { $DRY "$BIN/jaxtransfer" sweep "$@"; }
quoted() {  # a command whose arguments hold spaces: its dry run prints them quoted
    if [ -n "$DRY" ]; then printf '%q ' "$@" | sed 's/ $/\n/'; else "$@"; fi
}

# 1. Seed 1: the sweeps the gate is tuned on.
sweep --system $ALL "${LQR[@]}" --family diagonal --out $S/gate_tuning/diagonal
sweep --system $ALL "${LQR[@]}" --family diagonal --buffer-episodes 1 \
    --out $S/gate_tuning/diagonal_buffer1
sweep --system $TWO "${LQR[@]}" --family rotation_scale_random \
    --out $S/gate_tuning/rotation_scale_random
sweep --system $TWO "${LQR[@]}" --family rotation_scale_random --buffer-episodes 1 \
    --out $S/gate_tuning/rotation_scale_random_buffer1
sweep --system $ALL "${LQR[@]}" --family diagonal --buffer-episodes 1 --preset noisy \
    --workers 2 --out $S/gate_tuning_noisy/diagonal_buffer1
sweep --system $TWO "${LQR[@]}" --family rotation_scale_random --buffer-episodes 1 \
    --preset noisy --workers 2 --out $S/gate_tuning_noisy/rotation_scale_random_buffer1

# 2. The gate's margin and the forecast's width, tuned on seed 1 (tuning.json; with
# --predictive, tuning_predictive.json, for --gate-predictive).
for folder in $S/gate_tuning $S/gate_tuning_noisy; do
    $DRY "$BIN/python" -m jaxtransfer.experiments.tune_gate "$folder"
done
$DRY "$BIN/python" -m jaxtransfer.experiments.tune_gate --predictive $S/gate_tuning
gate() {  # --gate-margin and --forecast-width from a tuning.json
    if [ -n "$DRY" ] && [ ! -f "$1" ]; then
        echo "--gate-margin <margin of $1> --forecast-width <width>"
    else "$BIN/python" -c "import json, sys; t = json.load(open(sys.argv[1]));
print('--gate-margin', t['margin'], '--forecast-width', t['width'])" "$1"; fi
}
# The clean preset's defaults in SweepConfig came from the last tuning: if the new
# tuning.json differs, update them (and docs/safety.md) before committing.
CLEAN=$(gate $S/gate_tuning/tuning.json)
NOISY=$(gate $S/gate_tuning_noisy/tuning.json)

# 3. Seed 0, 4096 faults: the evaluation under that gate.
EVAL=(--controller lqr --faults 4096 --buffer-episodes 1)
# shellcheck disable=SC2086  # $CLEAN and $NOISY are lists of options
sweep --system $ALL "${EVAL[@]}" --family diagonal $CLEAN \
    --out $S/safe_adaptation/diagonal
# shellcheck disable=SC2086
sweep --system $TWO "${EVAL[@]}" --family rotation_scale_random $CLEAN \
    --out $S/safe_adaptation/rotation_scale_random
# shellcheck disable=SC2086
sweep --system $ALL "${EVAL[@]}" --family diagonal --preset noisy $NOISY --workers 2 \
    --out $S/safe_adaptation_noisy/diagonal
# shellcheck disable=SC2086
sweep --system $TWO "${EVAL[@]}" --family rotation_scale_random --preset noisy $NOISY \
    --workers 2 --out $S/safe_adaptation_noisy/rotation_scale_random

# The noisy cart-pole with the structured fit's cut-off at 1e-3 (docs/safety_noise.md): the
# seed-1 check (re-gated offline at the noisy margin), then the seed-0 evaluation.
sweep --system cartpole "${LQR[@]}" --family diagonal --buffer-episodes 1 --preset noisy \
    --fit-rcond 1e-3 --workers 2 --out $S/fit_rcond_noisy/tuning_diagonal_buffer1
# shellcheck disable=SC2086
sweep --system cartpole "${EVAL[@]}" --family diagonal --preset noisy $NOISY \
    --fit-rcond 1e-3 --workers 2 --out $S/fit_rcond_noisy/diagonal

# The cut-off chosen per fit by cross-validation (--fit-rcond gcv) on every noisy
# cell: seed-1 tuning sweeps, the gate tuned on them, then the seed-0 evaluation.
GCV=(--buffer-episodes 1 --preset noisy --fit-rcond gcv --workers 2 --pin-workers)
sweep --system $ALL "${LQR[@]}" --family diagonal "${GCV[@]}" \
    --out $S/fit_rcond_noisy/gcv_tuning/diagonal_buffer1
sweep --system $TWO "${LQR[@]}" --family rotation_scale_random "${GCV[@]}" \
    --out $S/fit_rcond_noisy/gcv_tuning/rotation_scale_random_buffer1
$DRY "$BIN/python" -m jaxtransfer.experiments.tune_gate $S/fit_rcond_noisy/gcv_tuning
$DRY "$BIN/python" -m jaxtransfer.experiments.tune_gate --predictive \
    $S/fit_rcond_noisy/gcv_tuning
GCV_GATE=$(gate $S/fit_rcond_noisy/gcv_tuning/tuning.json)
# shellcheck disable=SC2086
sweep --system $ALL --controller lqr --faults 4096 --family diagonal "${GCV[@]}" \
    $GCV_GATE --out $S/fit_rcond_noisy/gcv/diagonal
# shellcheck disable=SC2086
sweep --system $TWO --controller lqr --faults 4096 --family rotation_scale_random \
    "${GCV[@]}" $GCV_GATE --out $S/fit_rcond_noisy/gcv/rotation_scale_random
# Without noise: the clean cart-pole's first 256 seed-1 tuning faults with the
# cross-validated cut-off, and the same without it.
CHECK=(--system cartpole --controller lqr --faults 256 --seed 1 --gate-margin 0.0
    --forecast-width 0.95 --family $S/gate_tuning/diagonal_buffer1/cartpole/lqr/arrays.npz
    --buffer-episodes 1 --workers 2 --pin-workers)
sweep "${CHECK[@]}" --fit-rcond gcv --out $S/fit_rcond_clean/gcv_tuning256
sweep "${CHECK[@]}" --chunk-size 128 --out $S/fit_rcond_clean/default_tuning256
$DRY "$BIN/python" benchmarks/sweep_agreement.py $S/fit_rcond_clean/default_tuning256 \
    $S/fit_rcond_clean/gcv_tuning256 \
    --out results/benchmarks/sweep_agreement_fit_rcond_clean.json

# 4. How much data: the buffer study.
$DRY "$BIN/python" -m jaxtransfer.experiments.buffer_study --out $S/buffer_study

# 5. Where the strategies had not run: several inputs (the spacecraft), PPO and MPC.
# shellcheck disable=SC2086
# In two workers pinned to one CPU each: a one-CPU process runs jaxlib's LAPACK
# kernels inline, where two threads can deadlock in them (docs/safety.md).
sweep --system spacecraft --controller lqr --faults 1024 --buffer-episodes 1 \
    --family actuators $CLEAN --workers 2 --pin-workers \
    --out $S/safe_adaptation/actuators
# The same with the buffer excited about pi_s's executed action (docs/safety_spacecraft.md).
# shellcheck disable=SC2086
sweep --system spacecraft --controller lqr --faults 1024 --buffer-episodes 1 \
    --family actuators $CLEAN --buffer-dither 0.1 --chunk-size 128 --workers 2 \
    --pin-workers --out $S/safe_adaptation/actuators_dither
# The dithered spacecraft's own seed-1 tuning sweep, and its gates (both kinds).
sweep --system spacecraft "${LQR[@]}" --family actuators --buffer-episodes 1 \
    --buffer-dither 0.1 --chunk-size 128 --workers 2 --pin-workers \
    --out $S/gate_tuning_actuators/actuators_dither_buffer1
$DRY "$BIN/python" -m jaxtransfer.experiments.tune_gate $S/gate_tuning_actuators
$DRY "$BIN/python" -m jaxtransfer.experiments.tune_gate --predictive \
    $S/gate_tuning_actuators
# shellcheck disable=SC2086
sweep --system $TWO --controller ppo --faults 1024 --buffer-episodes 1 \
    --family rotation_scale_random --finetune-budget-scale 0.25 --chunk-size 256 \
    $CLEAN --workers 2 --out $S/safe_adaptation_ppo/rotation_scale_random
# shellcheck disable=SC2086
sweep --system $TWO --controller mpc --faults 1024 --buffer-episodes 1 \
    --family rotation_scale_random --chunk-size 128 $CLEAN \
    --out $S/safe_adaptation_mpc/rotation_scale_random

# 6. Each fault with its own evaluation, buffer and forecast states
# (--states-per-fault), so that coverage over faults is a frequency; 7. the same on
# the paper preset (the authors' integrator and gains). Each: seed-1 tuning sweeps
# (a buffer of 1 episode), their gate, and the seed-0 evaluation under it.
tuned_cells() {  # tuned_cells TUNING_FOLDER EVALUATION_FOLDER SETTINGS...
    local tuning=$1 evaluation=$2 tuned
    shift 2
    sweep --system $ALL "${LQR[@]}" --buffer-episodes 1 "$@" --family diagonal \
        --out "$tuning/diagonal_buffer1"
    sweep --system $TWO "${LQR[@]}" --buffer-episodes 1 "$@" \
        --family rotation_scale_random --out "$tuning/rotation_scale_random_buffer1"
    $DRY "$BIN/python" -m jaxtransfer.experiments.tune_gate "$tuning"
    tuned=$(gate "$tuning/tuning.json")
    # shellcheck disable=SC2086  # $tuned is a list of options
    sweep --system $ALL "${EVAL[@]}" "$@" --family diagonal $tuned \
        --out "$evaluation/diagonal"
    # shellcheck disable=SC2086
    sweep --system $TWO "${EVAL[@]}" "$@" --family rotation_scale_random $tuned \
        --out "$evaluation/rotation_scale_random"
}
tuned_cells $S/gate_tuning_per_fault $S/safe_adaptation_per_fault --states-per-fault true
tuned_cells $S/gate_tuning_paper $S/safe_adaptation_paper --preset paper \
    --states-per-fault true
# 8. The forecast's cost: section 6 with 5 forecast states a candidate instead of 20
# (the forecasts are most of the strategies' cost), tuned again.
tuned_cells $S/gate_tuning_forecast5 $S/safe_adaptation_forecast5 \
    --states-per-fault true --forecast-episodes 5
# 9. The same with 10 forecast states (between sections 6 and 8).
tuned_cells $S/gate_tuning_forecast10 $S/safe_adaptation_forecast10 \
    --states-per-fault true --forecast-episodes 10
# 10. The dithered spacecraft with each fault's own states: its seed-1 tuning sweep,
# its gate, and the seed-0 evaluation under it (1024 faults each, as in step 5; about
# 7 min each at commit 021e06a).
SPACECRAFT=(--system spacecraft --family actuators --buffer-episodes 1 \
    --buffer-dither 0.1 --states-per-fault true --chunk-size 128 --workers 2 \
    --pin-workers)
sweep "${SPACECRAFT[@]}" "${LQR[@]}" \
    --out $S/gate_tuning_actuators_per_fault/actuators_dither_buffer1
$DRY "$BIN/python" -m jaxtransfer.experiments.tune_gate \
    $S/gate_tuning_actuators_per_fault
$DRY "$BIN/python" -m jaxtransfer.experiments.tune_gate --predictive \
    $S/gate_tuning_actuators_per_fault
# shellcheck disable=SC2046  # the gate's options
sweep "${SPACECRAFT[@]}" --controller lqr --faults 1024 \
    $(gate $S/gate_tuning_actuators_per_fault/tuning.json) \
    --out $S/safe_adaptation_per_fault/actuators_dither
# 11. Section 6 under noise, with the cut-off chosen by cross-validation (the setting
# docs/safety_noise.md recommends).
tuned_cells $S/gate_tuning_noisy_per_fault $S/safe_adaptation_noisy_per_fault \
    --preset noisy --states-per-fault true --fit-rcond gcv  # 16 min at commit 836db9e
# How much data under noise: step 4's study with step 11's settings and gate, on the
# rotations (9 min at commit 90c25b9, beside an MPC sweep) and the diagonal family.
NOISY="--preset noisy --fit-rcond gcv --states-per-fault true"
NOISY+=" $(gate $S/gate_tuning_noisy_per_fault/tuning.json)"
quoted "$BIN/python" -m jaxtransfer.experiments.buffer_study --sweep-options "$NOISY" \
    --out $S/buffer_study_noisy
quoted "$BIN/python" -m jaxtransfer.experiments.buffer_study --system $ALL \
    --family diagonal --sweep-options "$NOISY" --out $S/buffer_study_noisy_diagonal
# The gate for five-episode buffers under noise, tuned on seed 1
# (docs/safety_noise.md re-gates the studies' five-episode cells with it offline).
FIVE=("${LQR[@]}" --buffer-episodes 5 --preset noisy --states-per-fault true
    --fit-rcond gcv)
sweep --system $TWO "${FIVE[@]}" --family rotation_scale_random \
    --out $S/gate_tuning_noisy_per_fault_buffer5/rotation_scale_random
sweep --system $ALL "${FIVE[@]}" --family diagonal \
    --out $S/gate_tuning_noisy_per_fault_buffer5/diagonal
$DRY "$BIN/python" -m jaxtransfer.experiments.tune_gate \
    $S/gate_tuning_noisy_per_fault_buffer5
rotation_cells() {  # rotation_cells CONTROLLER TUNING_FOLDER EVALUATION_FOLDER SETTINGS...
    # Seed 1's tuning sweep on the rotations, the gate tuned on it (both kinds), and
    # the seed-0 evaluation under that gate.
    local controller=$1 tuning=$2 evaluation=$3
    shift 3
    sweep "$@" --seed 1 --gate-margin 0.0 --forecast-width 0.95 \
        --out "$tuning/rotation_scale_random_buffer1"
    $DRY "$BIN/python" -m jaxtransfer.experiments.tune_gate --controller "$controller" \
        "$tuning"
    $DRY "$BIN/python" -m jaxtransfer.experiments.tune_gate --controller "$controller" \
        --predictive "$tuning"
    # shellcheck disable=SC2046  # the gate's options
    sweep "$@" $(gate "$tuning/tuning.json") --out "$evaluation/rotation_scale_random"
}
# 12. MPC with each fault's own states: the seed-1 tuning sweep on the rotations (a
# one-episode buffer, 1024 faults a cell as in step 5), its gate tuned on the MPC
# sweeps alone, and the seed-0 evaluation under it. Each sweep took about 1.7 h before
# the iLQR's kept sums (fb4e67d): 5990 s at 251558c and 6538 s at f0231b2, beside
# other work (the pendulum's chunks of 128 faults about 10 min each).
MPC=(--system $TWO --controller mpc --faults 1024 --buffer-episodes 1 \
    --family rotation_scale_random --chunk-size 128 --states-per-fault true)
rotation_cells mpc $S/gate_tuning_mpc_per_fault $S/safe_adaptation_mpc_per_fault \
    "${MPC[@]}"
# 13. Step 12 on the paper preset (whole-plan execution, no clip on the transformed
# action), in two workers (about 8 min a sweep at commit 578207e).
rotation_cells mpc $S/gate_tuning_mpc_paper $S/safe_adaptation_mpc_paper "${MPC[@]}" \
    --preset paper --workers 2
# 14. PPO on the paper preset, the same design: each fault's own states, a one-episode
# buffer, the rotations (1024 faults a cell), its own gate tuned on seed 1's PPO
# sweeps. The fine-tunes run at 2 % of the paper's budget (1-2 updates), since these
# sweeps measure the strategies, not RL (about 6-7 min a sweep at commits 578207e to
# 70a082d). 15. The same on the clean preset.
PPO=(--system $TWO --controller ppo --faults 1024 --buffer-episodes 1 \
    --family rotation_scale_random --finetune-budget-scale 0.02 --chunk-size 256 \
    --states-per-fault true --workers 2)
rotation_cells ppo $S/gate_tuning_ppo_paper $S/safe_adaptation_ppo_paper "${PPO[@]}" \
    --preset paper
rotation_cells ppo $S/gate_tuning_ppo_per_fault $S/safe_adaptation_ppo_per_fault \
    "${PPO[@]}"
# 16. Step 15's evaluation on fresh faults (seed 2) under step 14's gate (margin 0.75,
# width 1.75): the clean preset's seed-1 margin of 0 missed the harm target on seed 0
# (docs/safety_per_fault.md, "Under PPO on the clean preset"). About 7 min at commit a1d4e08.
# shellcheck disable=SC2046  # the gate's options
sweep "${PPO[@]}" --seed 2 $(gate $S/gate_tuning_ppo_paper/tuning.json) \
    --out $S/ppo_gate_check/rotation_scale_random_seed2
# 17. Steps 13's and 14's evaluations on fresh faults (seed 2) under their own gates
# (about 7 min each at commits 66c1709 and 10f0a29).
# shellcheck disable=SC2046  # the gate's options
sweep "${MPC[@]}" --preset paper --workers 2 --seed 2 \
    $(gate $S/gate_tuning_mpc_paper/tuning.json) \
    --out $S/mpc_gate_check/rotation_scale_random_paper_seed2
# shellcheck disable=SC2046
sweep "${PPO[@]}" --preset paper --seed 2 $(gate $S/gate_tuning_ppo_paper/tuning.json) \
    --out $S/ppo_gate_check/rotation_scale_random_paper_seed2
# 18. Step 13 on the diagonal family, every single-input system (1024 faults a cell,
# a one-episode buffer, each fault's own states, two workers; 55 min for the tuning
# sweep at commit c68fbe8, the temperature's and the cart-pole's plans most of it). Its
# seed-1 sweep joins the rotations' in gate_tuning_mpc_paper, so that one MPC gate of
# the paper preset is tuned on both families (docs/safety_per_fault.md, "Under MPC on the paper
# preset"): margin 1.75, where the rotations alone gave 0.0. Step 13's evaluations ran
# under the rotations' gate, before this sweep existed (their own READMEs say so); a
# rerun of step 13 with this folder present tunes on both families and evaluates the
# rotations again at 1.75, which docs/safety_per_fault.md gives re-gated offline.
DIAGONAL_MPC=(--system $ALL --controller mpc --faults 1024 --buffer-episodes 1 \
    --family diagonal --chunk-size 128 --states-per-fault true --preset paper --workers 2)
sweep "${DIAGONAL_MPC[@]}" --seed 1 --gate-margin 0.0 --forecast-width 0.95 \
    --out $S/gate_tuning_mpc_paper/diagonal_buffer1
$DRY "$BIN/python" -m jaxtransfer.experiments.tune_gate --controller mpc \
    $S/gate_tuning_mpc_paper
$DRY "$BIN/python" -m jaxtransfer.experiments.tune_gate --controller mpc --predictive \
    $S/gate_tuning_mpc_paper
# shellcheck disable=SC2046  # the gate's options
sweep "${DIAGONAL_MPC[@]}" $(gate $S/gate_tuning_mpc_paper/tuning.json) \
    --out $S/safe_adaptation_mpc_paper/diagonal
# 19. The gate's margin by the harm's upper bound instead of its rate
# (`tune_gate --confidence`, docs/safety.md "A margin from the harm's upper bound"):
# offline, on the tuning folders above; each writes tuning_confidence<C>.json.
for confidence in 0.8 0.9; do
    for tuned in "mpc gate_tuning_mpc_paper" "mpc gate_tuning_mpc_per_fault" \
        "ppo gate_tuning_ppo_paper" "ppo gate_tuning_ppo_per_fault" \
        "lqr gate_tuning_per_fault" "lqr gate_tuning_paper"; do
        read -r controller folder <<< "$tuned"
        $DRY "$BIN/python" -m jaxtransfer.experiments.tune_gate --controller "$controller" \
            --confidence $confidence "$S/$folder"
    done
done
# 20. Step 14 (PPO, paper preset) on the diagonal family, every single-input system
# (1024 faults a cell, a one-episode buffer, each fault's own states, two workers; the
# seed-1 sweep 1457 s at commit 03ee428). Its seed-1 sweep joins the rotations' in
# gate_tuning_ppo_paper, so that the PPO gate of the paper preset is tuned on both
# families, as step 18 did for MPC; the margins came out as on the rotations alone
# (0.75 by the rate, 0.5 predictive, 1.5 and 2.25 by the bound at 0.8 and 0.9), so
# steps 14, 16, 17 and 19 compute what they did before it.
diagonal_cells() {  # controller, tuning folder, evaluation folder, sweep options...
    local controller=$1 tuning=$2 evaluation=$3 tuned
    shift 3
    sweep "$@" --seed 1 --gate-margin 0.0 --forecast-width 0.95 \
        --out "$tuning/diagonal_buffer1"
    for tuned in "" --predictive "--confidence 0.8" "--confidence 0.9"; do
        # shellcheck disable=SC2086  # an option and its value, or none
        $DRY "$BIN/python" -m jaxtransfer.experiments.tune_gate --controller "$controller" \
            $tuned "$tuning"
    done
    # shellcheck disable=SC2046  # the gate's options
    sweep "$@" $(gate "$tuning/tuning.json") --out "$evaluation/diagonal"
}
DIAGONAL_PPO=(--system $ALL --controller ppo --faults 1024 --buffer-episodes 1 \
    --family diagonal --finetune-budget-scale 0.02 --chunk-size 256 \
    --states-per-fault true --workers 2)
diagonal_cells ppo $S/gate_tuning_ppo_paper $S/safe_adaptation_ppo_paper \
    "${DIAGONAL_PPO[@]}" --preset paper
# 21. Step 20 on the clean preset (step 15's design; the seed-1 sweep 1524 s at commit
# c9a26a3). Its seed-1 sweep joins the rotations' in gate_tuning_ppo_per_fault, whose
# gate then comes out at margin 1.25 (the cart-pole's diagonal faults set it), where
# the rotations alone gave 0.0: a rerun of step 15 evaluates the rotations at 1.25,
# which docs/safety_per_fault.md gives re-gated offline ("Under PPO on the clean preset"), and
# step 19's bounds for this folder become 2.75 and 3.0.
diagonal_cells ppo $S/gate_tuning_ppo_per_fault $S/safe_adaptation_ppo_per_fault \
    "${DIAGONAL_PPO[@]}"
# 22. Step 12 (MPC, clean preset) on the diagonal family, every single-input system
# but the cart-pole (1024 faults a cell, a one-episode buffer, each fault's own states,
# two workers; the seed-1 sweep 15,600 s of chunk time at commit ca33dec, the
# temperature's two thirds of it). The cart-pole is left out: its clean MPC plans at
# every step, and a chunk of 128 of its faults outlasted a 2.8 h session (docs/safety.md,
# "What is not done yet"). Its seed-1 sweep joins the rotations' in
# gate_tuning_mpc_per_fault: the margins stay 0.0 (rate, predictive), 0.25 and 1.25
# (bound at 0.8 and 0.9), and the width goes from 1.8 to 1.75, which moves the forecast
# intervals' coverage but no choice: a rerun of step 12 evaluates the rotations at
# 1.75, which docs/safety_per_fault.md gives re-computed offline ("Under MPC", "The
# diagonal family"; the evaluation took 2238 s at commit cae1478).
DIAGONAL_MPC_CLEAN=(--system spring_mass,pendulum,temperature --controller mpc \
    --faults 1024 --buffer-episodes 1 --family diagonal --chunk-size 128 \
    --states-per-fault true --workers 2)
diagonal_cells mpc $S/gate_tuning_mpc_per_fault $S/safe_adaptation_mpc_per_fault \
    "${DIAGONAL_MPC_CLEAN[@]}"

# Last: every evaluation cell above against the safe-adaptation targets
# (tests/test_scorecard.py checks that the committed file is what this makes).
$DRY "$BIN/python" -m jaxtransfer.experiments.scorecard --out $S/scorecard.md \
    $S/safe_adaptation* $S/*_gate_check $S/fit_rcond_noisy/gcv
