"""The LQR sweep written in NumPy/SciPy as a careful user would, against ``jaxtransfer sweep``.

The baseline of issue 11's targets 2-4, written before the library is optimised. Per
fault it computes what ``jaxtransfer sweep --controller lqr`` computes: the source gain
``K_s`` (SciPy CARE, ``R = 1e-5``); the source model fitted to ``SOURCE_EPISODES`` (1)
episode of ``pi_s`` on ``P_s``; the target model fitted to ``BUFFER_EPISODES`` (5)
episodes of ``pi_s`` on ``P_t`` (least squares ``x_next = P [x; u]``, ``A = (P_x -
I)/dt``, ``B = P_u/dt``, terminated rows masked, singular values below ``1e-6 s_max``
dropped); the transforms ``S = B_t^+ (A_s - A_t)``, ``M = B_t^+ B_s`` of the known
(``A_t = F_A A_s``, ``B_t = F_B B_s``) and of the identified models; the oracle LQR on
``(A_t, B_t)`` and the certainty-equivalent LQR on ``(A_t_hat, B_t_hat)`` (SciPy
``solve_continuous_are`` per fault, there being no batched CARE in SciPy; a design that
fails or does not give ``Re eig(A - B K) < 0`` is invalid and gets ``K = 0``); then 10
evaluation episodes on ``P_t`` of each of the five policies (source, transfer_known,
transfer_identified, oracle, certainty_equivalent) with the env's reward, termination
and state bound. Out: ``(F, 10)`` returns and ``(F,)`` divergence flags per policy, the
designs' validity, the fit's rank and condition number, the identified model and the
mismatch residuals ``||(I - B_t B_t^+)[A_s - A_t, B_s]||_F``, under the library's
``arrays.npz`` names. Both follow the library's definitions (experiments/lqr.py and
adaptation.py): the identified transform goes through the estimated fault, ``F_hat =
(A_t_hat A_s_hat^+, B_t_hat B_s_hat^+)`` (the identity where it is not finite), with
``(S, M)`` of ``(A_s_hat, B_s_hat, F_hat_A A_s_hat, F_hat_B B_s_hat)``; a transformed
policy applies ``u = clip(S x + M (-K_s x))``; the identification buffer and the
source fit start from the library's held-out buffer states (``start_states``), not
from evaluation states. (The first version of this baseline used the gain ``M K_s -
S`` and the identified models directly, and reused the evaluation episodes as the
buffer; it was committed before the library changed to this spelling.)

How it is batched (float32 rollouts; float64 fits, pseudo-inverses and Riccati, as the
library): rollouts are ``soa_rollout.py``'s NumPy structure-of-arrays step over
``(episodes, faults)``; the 5 buffer episodes of ``pi_s`` on ``P_t`` accumulate, in
float64, the normal equations ``Z^T Z``, ``Z^T Y`` as they run (55 episodes per fault,
as the library); the fits are a batched ``eigh`` of the ``(F, n+1, n+1)`` Gram
matrices with the SVD's truncation rule on ``s = sqrt(eig)``; the pseudo-inverses are
``np.linalg.pinv`` on stacks; ``eig`` of the closed loops is batched after the CARE
loop; the five policies run in chunks of ``--chunk`` (policy, fault) pairs.

A second, clearly labelled baseline (``numpy_per_fault_loop``) runs the same code one
fault at a time in a Python loop (the source design once; each fault's episodes and
policies still vectorised) on the first ``--loop-faults`` faults, extrapolated to all,
and checked to give arrays equal to the batched ones.

Timed: the batched baseline runs in a fresh process (``--worker batched``) that
imports only NumPy, SciPy and ``soa_rollout.py``'s NumPy code (no JAX, no
jaxtransfer); its wall clock from start to exit includes the interpreter, the imports
and reading the inputs, and it reports its stages (source design and fit, source
buffer rollouts, fits, transforms, CARE, evaluation). The inputs all sides share
(faults of ``jaxtransfer.faults.sample``, the evaluation and buffer states of
``experiments.adaptation.start_states``, the linearisation ``jaxtransfer.linearize``)
are prepared beforehand by this process. Then ``jaxtransfer sweep --controller lqr
--strategy none`` runs on the same faults in a fresh process, cold (an empty
``JAXTRANSFER_CACHE_DIR``), writing into a
temporary folder; its wall clock includes its chunk files and plots. Both get
``OPENBLAS_NUM_THREADS=1`` unless it is set. Cross-check against its ``arrays.npz``:
per policy, the fraction of faults whose mean return agrees within 1 % (the disagreeing
ones listed), divergence and validity flags, rank, condition number and residuals, and
the source fit (NumPy's, the library's, the library's at ``x0`` + 1 ulp, and NumPy's
fit of the library's own source episode). The bang-bang source episode is chaotic: one
ulp moves the identified source model by up to ~15 % (spring), and with it
``mismatch_identified`` and ``transfer_identified``.

    python benchmarks/numpy_sweep.py --system spring_mass --family rotation_scale_random \\
        --faults 4096 --preset paper --out results/benchmarks/numpy_sweep.json
    python benchmarks/numpy_sweep.py --system all --family diagonal --faults 4096 \\
        --preset paper --out results/benchmarks/numpy_sweep_all.json
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import scipy.linalg
from _common import finish, provenance
from soa_rollout import (
    FLUSH_EVERY,
    SYSTEMS,
    EnvSpec,
    _dot,
    action,
    env_step,
    flush_subnormals,
    initial_carry,
    layout,
    sample_faults,
    source_gain,
)

POLICIES = (
    "source",
    "transfer_known",
    "transfer_identified",
    "oracle",
    "certainty_equivalent",
)
RCOND = 1e-6
"""Relative singular-value cut-off of the fits (the library's ``identify.RCOND``)."""
SOURCE_EPISODES = 1
BUFFER_EPISODES = 5


# --------------------------------------------------------------------------------------
# The NumPy baseline
# --------------------------------------------------------------------------------------


class NormalEquations:
    """Float64 running sums ``Z^T Z`` and ``Z^T Y`` of ``z = [x; u]``, ``y = x_next``.

    Kept per (buffer episode, fault) as ``(rows, F)`` arrays, one per entry, and summed
    over the episodes at the end. Terminated (invalid) rows are masked out.
    """

    def __init__(self, n: int, rows: int, faults: int):
        self.n, self.rows, p = n, rows, n + 1
        zeros = lambda: np.zeros((rows, faults))
        self.G = {(a, b): zeros() for a in range(p) for b in range(a, p)}
        self.C = {(a, k): zeros() for a in range(p) for k in range(n)}

    def add(self, x, u, x_next, done):
        """One step: ``x, x_next``: ``n`` arrays ``(E, F)``; ``u``, ``done``: ``(E, F)``."""
        r = self.rows
        z = [np.asarray(c[:r], np.float64) for c in (*x, u)]
        if done is not None:
            valid = ~done[:r]
            z = [c * valid for c in z]
        y = [np.asarray(c[:r], np.float64) for c in x_next]
        for (a, b), total in self.G.items():
            total += z[a] * z[b]
        for (a, k), total in self.C.items():
            total += z[a] * y[k]

    def matrices(self):
        """``G: (F, p, p)`` and ``C: (F, p, n)``, ``p = n + 1``."""
        p, faults = self.n + 1, next(iter(self.G.values())).shape[1]
        G = np.zeros((faults, p, p))
        C = np.zeros((faults, p, self.n))
        for (a, b), total in self.G.items():
            G[:, a, b] = G[:, b, a] = total.sum(0)
        for (a, k), total in self.C.items():
            C[:, a, k] = total.sum(0)
        return G, C


def rollout(spec, K, F_A, F_B, x0s, buffer_rows=0, S=None, M=None):
    """Episodes of ``u = clip(S x + M (-K x))`` on every fault: ``(returns, diverged,
    normal)``; without ``S``, ``M`` the plain ``u = clip(-K x)``.

    Args:
        spec: the ``EnvSpec``. K: ``(1, n)`` shared or ``(F, 1, n)`` per-fault gains.
        F_A, F_B: ``(F, n, n)`` float32. x0s: ``(E, n)`` float32.
        buffer_rows: accumulate :class:`NormalEquations` over the first this many
            episodes (0: none).
        S: ``(F, 1, n)``, M: ``(F, 1, 1)`` float32 per-fault transforms, or ``None``.

    Returns:
        ``returns: (F, E)`` float32, ``diverged: (F, E)`` bool and the
        :class:`NormalEquations` (or ``None``).
    """
    F_A_rows, F_B_rows, x0 = layout(np, F_A, F_B, x0s)
    K = np.asarray(K, np.float32)
    if K.ndim == 2:
        negated = [-float(k) for k in K[0]]
    else:
        negated = [-K[:, 0, j] for j in range(K.shape[-1])]
    if S is not None:
        S_rows = [np.asarray(S[:, 0, j], np.float32) for j in range(S.shape[-1])]
        M_gain = np.asarray(M[:, 0, 0], np.float32)
    normal = (
        NormalEquations(len(x0), buffer_rows, F_A.shape[0]) if buffer_rows else None
    )
    carry = initial_carry(spec, np, x0)
    for t in range(spec.episode_length):
        if S is None:
            u = action(spec, np, negated, carry[0])
        else:  # the library's order: S x + M u_s, u_s = -K x, then the clip
            u_s = _dot(negated, carry[0])
            u = _dot(S_rows, carry[0])
            u += M_gain * u_s
            np.clip(u, -spec.action_limit, spec.action_limit, out=u)
        following = env_step(spec, np, F_A_rows, F_B_rows, carry, u)
        if t % FLUSH_EVERY == FLUSH_EVERY - 1:
            flush_subnormals(following)
        if normal is not None:
            normal.add(carry[0], u, following[0], carry[2])
        carry = following
    return carry[3].T, (carry[4] >= spec.state_bound).T, normal


def fit(G, C, dt):
    """Least squares from the normal equations, with the SVD's truncation rule.

    Args:
        G: ``(F, p, p)`` ``Z^T Z``. C: ``(F, p, n)`` ``Z^T Y``. dt: the step.

    Returns:
        ``A: (F, n, n)``, ``B: (F, n, 1)`` float64, ``rank: (F,)`` and ``condition:
        (F,)`` (``s_max / s_min`` of ``Z``, inf when rank-deficient).
    """
    n = C.shape[-1]
    eigenvalues, V = np.linalg.eigh(G)  # ascending
    s = np.sqrt(np.maximum(eigenvalues, 0.0))
    keep = s > RCOND * s[:, -1:]
    inverse = np.where(keep, 1.0 / np.where(keep, eigenvalues, 1.0), 0.0)
    P_T = V @ (inverse[:, :, None] * (np.swapaxes(V, 1, 2) @ C))
    P = np.swapaxes(P_T, 1, 2)
    A = (P[:, :, :n] - np.eye(n)) / dt
    B = P[:, :, n:] / dt
    with np.errstate(divide="ignore"):
        condition = np.where(keep.all(-1), s[:, -1] / s[:, 0], np.inf)
    return A, B, keep.sum(-1), condition


def transform(A_src, B_src, A_tgt, B_tgt):
    """``(S, M)`` float32 and the mismatch ``||(I - B_t B_t^+)[A_s - A_t, B_s]||_F``.

    ``S = B_t^+ (A_s - A_t)``, ``M = B_t^+ B_s`` in float64, stacks ``(F, ...)``.
    """
    A_src, B_src, A_tgt, B_tgt = (
        np.asarray(v, np.float64) for v in (A_src, B_src, A_tgt, B_tgt)
    )
    B_pinv = np.linalg.pinv(B_tgt)
    S = (B_pinv @ (A_src - A_tgt)).astype(np.float32)
    M = (B_pinv @ np.broadcast_to(B_src, B_tgt.shape)).astype(np.float32)
    n = A_tgt.shape[-1]
    wanted = np.concatenate(
        [A_src - A_tgt, np.broadcast_to(B_src, B_tgt.shape)], axis=-1
    )
    mismatch = np.linalg.norm((np.eye(n) - B_tgt @ B_pinv) @ wanted, axis=(-2, -1))
    return S, M, mismatch


def estimated_target(A_s_hat, B_s_hat, A_t_hat, B_t_hat):
    """The library's identified target model: ``F_hat A_s_hat``, ``F_hat B_s_hat`` with
    ``F_hat = (A_t_hat A_s_hat^+, B_t_hat B_s_hat^+)`` rounded to float32 (the
    identity where not finite), as ``experiments.adaptation.adapt``."""
    F_A = (A_t_hat @ np.linalg.pinv(A_s_hat)).astype(np.float32)
    F_B = (B_t_hat @ np.linalg.pinv(B_s_hat)).astype(np.float32)
    finite = np.isfinite(F_A).all(axis=(-2, -1)) & np.isfinite(F_B).all(axis=(-2, -1))
    eye = np.eye(F_A.shape[-1], dtype=np.float32)
    F_A = np.where(finite[:, None, None], F_A, eye)
    F_B = np.where(finite[:, None, None], F_B, eye)
    A_s32, B_s32 = (np.asarray(v, np.float32) for v in (A_s_hat, B_s_hat))
    return F_A @ A_s32, F_B @ B_s32


def care_gains(A, B, Q, R):
    """SciPy CARE per fault: ``(K: (F, 1, n) float32, valid: (F,))``; invalid ``K = 0``.

    Valid: the solve succeeded, ``K`` is finite and ``Re eig(A - B K) < 0``.
    """
    K = np.full((A.shape[0], 1, A.shape[-1]), np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", scipy.linalg.LinAlgWarning)
        for i in range(A.shape[0]):
            try:
                X = scipy.linalg.solve_continuous_are(A[i], B[i], Q, R)
            except (np.linalg.LinAlgError, ValueError):
                continue
            K[i] = np.linalg.solve(R, B[i].T @ X)
    finite = np.isfinite(K).all(axis=(-2, -1))
    closed = np.where(
        finite[:, None, None], A - B @ np.nan_to_num(K), -np.eye(A.shape[-1])
    )
    valid = finite & (np.linalg.eigvals(closed).real < 0).all(-1)
    return np.where(valid[:, None, None], K, 0.0).astype(np.float32), valid


def source(spec, inputs):
    """What every fault shares: ``{"K_s": (1, n) float32, "A_s_hat", "B_s_hat"}``.

    ``K_s`` from SciPy's CARE on the linearisation; the source model fitted to
    ``SOURCE_EPISODES`` episodes of ``pi_s`` on ``P_s`` from the buffer states.
    """
    A_s, B_s = inputs["A_s"], inputs["B_s"]
    x0s_buffer = inputs["x0s_buffer"]
    Q, R = np.asarray(spec.Q), np.asarray(spec.R)
    X = scipy.linalg.solve_continuous_are(
        A_s.astype(np.float64), B_s.astype(np.float64), Q, R
    )
    K_s = np.linalg.solve(R, B_s.T @ X).astype(np.float32)
    eye = np.eye(A_s.shape[0], dtype=np.float32)[None]
    start = x0s_buffer[:SOURCE_EPISODES]
    *_, normal = rollout(spec, K_s, eye, eye, start, SOURCE_EPISODES)
    A_s_hat, B_s_hat, _, _ = fit(*normal.matrices(), spec.dt)
    return {"K_s": K_s, "A_s_hat": A_s_hat[0], "B_s_hat": B_s_hat[0]}


def sweep(spec, inputs, shared, chunk, clock):
    """The per-fault computation for all faults of ``inputs`` at once (batched).

    Args:
        spec: the ``EnvSpec``. inputs: ``F_A``, ``F_B`` ``(F, n, n)``, ``x0s`` ``(E, n)``,
            ``A_s`` ``(n, n)``, ``B_s`` ``(n, 1)`` float32 arrays.
        shared: :func:`source`'s output.
        chunk: (policy, fault) pairs per evaluation rollout.
        clock: a :class:`Stopwatch`, called after each stage.

    Returns:
        The per-fault arrays, named as the library's ``arrays.npz``.
    """
    F_A, F_B, x0s = inputs["F_A"], inputs["F_B"], inputs["x0s"]
    x0s_buffer = inputs["x0s_buffer"][:BUFFER_EPISODES]
    A_s, B_s = inputs["A_s"], inputs["B_s"]
    K_s, A_s_hat, B_s_hat = shared["K_s"], shared["A_s_hat"], shared["B_s_hat"]
    Q, R = np.asarray(spec.Q), np.asarray(spec.R)
    n, faults = A_s.shape[0], F_A.shape[0]
    out = {}

    *_, normal = rollout(spec, K_s, F_A, F_B, x0s_buffer, BUFFER_EPISODES)
    clock("rollout_buffer")

    A_t_hat, B_t_hat, rank, condition = fit(*normal.matrices(), spec.dt)
    out |= {
        "identified_A_t": A_t_hat,
        "identified_B_t": B_t_hat,
        "identified_full_rank": rank == n + 1,
        "identified_condition": condition,
    }
    clock("fits")

    A_t, B_t = F_A @ A_s, F_B @ B_s
    S_known, M_known, out["mismatch_known"] = transform(A_s, B_s, A_t, B_t)
    A_t_id, B_t_id = estimated_target(A_s_hat, B_s_hat, A_t_hat, B_t_hat)
    S_id, M_id, _ = transform(A_s_hat, B_s_hat, A_t_id, B_t_id)
    *_, out["mismatch_identified"] = transform(A_s_hat, B_s_hat, A_t_hat, B_t_hat)
    clock("transforms")

    K_oracle, out["oracle_valid"] = care_gains(
        A_t.astype(np.float64), B_t.astype(np.float64), Q, R
    )
    K_ce, out["certainty_equivalent_valid"] = care_gains(A_t_hat, B_t_hat, Q, R)
    clock("care")

    K_tile = np.broadcast_to(K_s, (faults, *K_s.shape))
    S_none = np.zeros_like(S_known)
    M_none = np.ones_like(M_known)
    gains = np.concatenate([K_tile, K_tile, K_tile, K_oracle, K_ce])
    S_all = np.concatenate([S_none, S_known, S_id, S_none, S_none])
    M_all = np.concatenate([M_none, M_known, M_id, M_none, M_none])
    pairs = gains.shape[0]
    tiled = lambda F: np.concatenate([F] * len(POLICIES))  # noqa: E731
    F_A_pairs, F_B_pairs = tiled(F_A), tiled(F_B)
    returns, diverged = [], []
    for start in range(0, pairs, chunk):
        piece = slice(start, start + chunk)
        r, d, _ = rollout(
            spec,
            gains[piece],
            F_A_pairs[piece],
            F_B_pairs[piece],
            x0s,
            S=S_all[piece],
            M=M_all[piece],
        )
        returns.append(r)
        diverged.append(d)
    returns = np.concatenate(returns).reshape(len(POLICIES), faults, -1)
    diverged = np.concatenate(diverged).reshape(len(POLICIES), faults, -1)
    for i, name in enumerate(POLICIES):
        out[f"returns_{name}"] = returns[i]
        out[f"diverged_{name}"] = diverged[i].any(-1)
    clock("evaluation")
    return out


class Stopwatch:
    """``stopwatch(stage)`` adds the time since its previous call to ``stages[stage]``."""

    def __init__(self):
        self.stages: dict[str, float] = {}
        self.mark = time.perf_counter()

    def __call__(self, stage: str) -> None:
        now = time.perf_counter()
        self.stages[stage] = self.stages.get(stage, 0.0) + now - self.mark
        self.mark = now


def seconds_since_process_start() -> float:
    """Wall time since this process started (Linux ``/proc``; 10 ms resolution)."""
    with open("/proc/self/stat") as file:
        start_ticks = int(file.read().rsplit(")", 1)[1].split()[19])
    with open("/proc/uptime") as file:
        uptime = float(file.read().split()[0])
    return uptime - start_ticks / os.sysconf("SC_CLK_TCK")


def _load_inputs(folder: Path, name: str):
    with np.load(folder / f"inputs_{name}.npz") as data:
        inputs = {k: data[k] for k in data.files if k != "spec"}
        return EnvSpec.from_json(json.loads(str(data["spec"]))), inputs


def batched_worker(folder: Path, systems: list[str], chunk: int) -> None:
    """The batched baseline's process, on ``folder/inputs_<system>.npz``.

    Writes ``folder/numpy_<system>.npz`` (per-fault arrays),
    ``folder/numpy_source_<system>.npz`` and ``folder/batched.json`` (stage times).
    """
    report = {"imports_done_s": round(seconds_since_process_start(), 3), "systems": {}}
    for name in systems:
        spec, inputs = _load_inputs(folder, name)
        clock = Stopwatch()
        shared = source(spec, inputs)
        clock("source_design_and_fit")
        batched = sweep(spec, inputs, shared, chunk, clock)
        np.savez(folder / f"numpy_{name}.npz", **batched)
        np.savez(folder / f"numpy_source_{name}.npz", **shared)
        report["systems"][name] = {
            "faults": inputs["F_A"].shape[0],
            "compute_s": round(sum(clock.stages.values()), 3),
            "stages_s": {k: round(v, 4) for k, v in clock.stages.items()},
        }
    report["process_s_before_exit"] = round(seconds_since_process_start(), 3)
    (folder / "batched.json").write_text(json.dumps(report, indent=1) + "\n")


def loop_worker(folder: Path, systems: list[str], chunk: int, loop_faults: int) -> None:
    """The per-fault loop's process: :func:`source` once, then :func:`sweep` one fault
    at a time on the first ``loop_faults`` faults, checked against the batched arrays.
    Writes ``folder/loop.json``."""
    report = {}
    for name in systems:
        spec, inputs = _load_inputs(folder, name)
        with np.load(folder / f"numpy_{name}.npz") as data:
            batched = dict(data)
        faults = inputs["F_A"].shape[0]
        count = min(loop_faults, faults)
        clock = Stopwatch()
        shared = source(spec, inputs)
        clock("source_design_and_fit")
        shared_s = clock.stages.pop("source_design_and_fit")
        per_fault = []
        for i in range(count):
            one = dict(
                inputs, F_A=inputs["F_A"][i : i + 1], F_B=inputs["F_B"][i : i + 1]
            )
            per_fault.append(sweep(spec, one, shared, chunk, clock))
        per_fault_s = sum(clock.stages.values()) / count
        report[name] = {
            "faults_timed": count,
            "source_design_and_fit_s": round(shared_s, 4),
            "s_per_fault": round(per_fault_s, 5),
            "extrapolated_to_all_faults_s": round(shared_s + per_fault_s * faults, 1),
            "stages_s_per_fault": {
                k: round(v / count, 5) for k, v in clock.stages.items()
            },
            "arrays_equal_to_batched": all(
                np.array_equal(
                    np.concatenate([r[k] for r in per_fault]),
                    batched[k][:count],
                    equal_nan=True,
                )
                for k in batched
            ),
        }
    (folder / "loop.json").write_text(json.dumps(report, indent=1) + "\n")


# --------------------------------------------------------------------------------------
# The benchmark: inputs, the two processes, the cross-check
# --------------------------------------------------------------------------------------


def prepare(name, preset, family, faults, seed, folder):
    """Writes ``folder/inputs_<name>.npz``: the inputs every side shares."""
    import jaxtransfer

    env = jaxtransfer.make(name, preset)
    F_A, F_B = sample_faults(family, env, faults, seed)
    A_s, B_s = (np.asarray(v, np.float32) for v in jaxtransfer.linearize(env.system))
    from jaxtransfer.experiments import SweepConfig
    from jaxtransfer.experiments.adaptation import start_states

    config = SweepConfig(system=name, controller="lqr", seed=seed, preset=preset)
    x0s, x0s_buffer = (np.asarray(v, np.float32) for v in start_states(env, config))
    np.savez(
        folder / f"inputs_{name}.npz",
        F_A=F_A,
        F_B=F_B,
        x0s=x0s,
        x0s_buffer=x0s_buffer,
        A_s=A_s,
        B_s=B_s,
        spec=np.asarray(json.dumps(EnvSpec.from_env(env).to_json())),
    )


def source_fit_check(name, preset, seed, ours):
    """The source fit, NumPy's against the library's (public API), and why they differ.

    ``ours``: the NumPy worker's ``K_s``, ``A_s_hat``, ``B_s_hat``. Also fits the
    library's own source episode with :func:`fit`, and refits the library with the
    initial state moved by one float32 ulp: the bang-bang source episode is chaotic,
    so the identified source model (and everything built on it) moves with it.
    """
    import jaxtransfer
    from jaxtransfer.experiments import SweepConfig
    from jaxtransfer.experiments.adaptation import start_states

    env = jaxtransfer.make(name, preset)
    K_s = source_gain(env)
    config = SweepConfig(system=name, controller="lqr", seed=seed, preset=preset)
    x0 = np.asarray(start_states(env, config)[1][0], np.float32)
    nominal = jaxtransfer.no_fault(env.system.state_dim)

    def library_fit(x0):
        t = jaxtransfer.rollout(env, jaxtransfer.linear_feedback, K_s, nominal, x0)
        A, B, _ = jaxtransfer.fit_linear(t.x, t.u, t.x_next, env.dt, mask=t.valid)
        return t, np.concatenate([np.asarray(A), np.asarray(B)], 1)

    trajectory, library = library_fit(x0)
    _, nudged = library_fit(np.nextafter(x0, np.float32(np.inf)))
    valid = np.asarray(trajectory.valid, np.float64)[:, None]
    Z = np.concatenate([trajectory.x, trajectory.u], 1).astype(np.float64) * valid
    Y = np.asarray(trajectory.x_next, np.float64)
    A, B, _, _ = fit((Z.T @ Z)[None], (Z.T @ Y)[None], env.dt)
    refit = np.concatenate([A[0], B[0]], 1)
    numpy = np.concatenate([ours["A_s_hat"], ours["B_s_hat"]], 1)
    scale = np.abs(library).max()
    return {
        "K_s_max_rel_diff": float(np.abs(ours["K_s"] - K_s).max() / np.abs(K_s).max()),
        "library_AB_hat": np.asarray(library, np.float64).round(4).tolist(),
        "numpy_AB_hat": np.asarray(numpy, np.float64).round(4).tolist(),
        "max_rel_diff_numpy_vs_library": float(np.abs(numpy - library).max() / scale),
        "max_rel_diff_library_x0_plus_1ulp": float(
            np.abs(nudged - library).max() / scale
        ),
        "max_rel_diff_numpy_fit_of_library_episode": float(
            np.abs(refit - library).max() / scale
        ),
    }


def sweep_command(
    out: Path,
    faults: int,
    systems,
    *extra: str,
    family: str = "diagonal",
    preset: str = "clean",
    seed: int = 0,
    strategy: str = "none",
) -> list[str]:
    """The argv of ``jaxtransfer sweep --controller lqr`` on ``systems`` (``--out``
    last), the library side of this benchmark and of ``lqr_sweep.py``."""
    return [
        str(Path(sys.executable).with_name("jaxtransfer")),
        "sweep",
        "--system",
        ",".join(systems),
        "--controller",
        "lqr",
        "--family",
        family,
        "--faults",
        str(faults),
        "--preset",
        preset,
        "--seed",
        str(seed),
        "--strategy",
        strategy,
        *extra,
        "--out",
        str(out),
    ]


def timed_process(command, env):
    """``(wall_s, load_start, load_end)`` of a subprocess run to completion."""
    load_start = os.getloadavg()[0]
    start = time.perf_counter()
    subprocess.run(command, env=env, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - start, load_start, os.getloadavg()[0]


def agreement(ours, library):
    """Cross-check of the NumPy arrays against the library's ``arrays.npz``."""
    result = {}
    for policy in POLICIES:
        J, J_lib = (
            ours[f"returns_{policy}"].mean(-1),
            library[f"returns_{policy}"].mean(-1),
        )
        close = np.isclose(J, J_lib, rtol=1e-2, atol=1e-3)
        worst = np.argsort(-np.abs(J - J_lib))[: min(5, int((~close).sum()))]
        result[policy] = {
            "mean_return_within_1pct": float(close.mean()),
            "faults_outside": int((~close).sum()),
            "of_which_library_diverged": int(
                (~close & library[f"diverged_{policy}"].astype(bool)).sum()
            ),
            "worst": [
                {"fault": int(i), "numpy": float(J[i]), "library": float(J_lib[i])}
                for i in worst
            ],
            "diverged_equal": float(
                np.mean(ours[f"diverged_{policy}"] == library[f"diverged_{policy}"])
            ),
        }
    for flag in ("oracle_valid", "certainty_equivalent_valid", "identified_full_rank"):
        result[flag] = {
            "equal": float(
                np.mean(ours[flag].astype(bool) == library[flag].astype(bool))
            ),
            "numpy_true": int(ours[flag].sum()),
            "library_true": int(library[flag].sum()),
        }
    for key in ("identified_condition", "mismatch_known", "mismatch_identified"):
        a, b = ours[key], library[key].astype(np.float64)
        finite = np.isfinite(a) & np.isfinite(b)
        rel = np.abs(a - b)[finite] / np.maximum(np.abs(b[finite]), 1e-6)
        result[key] = {
            "median_rel_diff": float(np.median(rel)) if rel.size else None,
            "within_1pct_or_1e-4": float(
                np.mean(
                    np.isclose(a, b, rtol=1e-2, atol=1e-4)
                    | (~np.isfinite(a) & ~np.isfinite(b))
                )
            ),
        }
    return result


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--system", default="spring_mass", help="a system or 'all'")
    parser.add_argument("--family", default="rotation_scale_random")
    parser.add_argument("--faults", type=int, default=4096)
    parser.add_argument("--preset", default="paper", choices=("paper", "clean"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--chunk", type=int, default=4096, help="(policy, fault) pairs per rollout"
    )
    parser.add_argument(
        "--loop-faults", type=int, default=32, help="faults the per-fault loop times"
    )
    parser.add_argument(
        "--out", type=Path, default=Path("results/benchmarks/numpy_sweep.json")
    )
    parser.add_argument(
        "--worker", nargs=2, metavar=("MODE", "DIR"), help=argparse.SUPPRESS
    )
    args = parser.parse_args()
    systems = list(SYSTEMS) if args.system == "all" else args.system.split(",")
    if args.worker is not None:
        mode, folder = args.worker[0], Path(args.worker[1])
        if mode == "batched":
            batched_worker(folder, systems, args.chunk)
        else:
            loop_worker(folder, systems, args.chunk, args.loop_faults)
        return

    env = dict(os.environ)
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    result = provenance() | {
        "OPENBLAS_NUM_THREADS": env["OPENBLAS_NUM_THREADS"],  # the workers'
        "faults": args.faults,
        "family": args.family,
        "preset": args.preset,
        "seed": args.seed,
        "work": "both sides: 5 policies x 10 episodes and 5 buffer episodes (55 per "
        "fault), 2 fits (source once, target per fault), 2 transforms and 2 CARE per "
        "fault; the library with --strategy none (the plain sweep)",
    }
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for name in systems:
            prepare(name, args.preset, args.family, args.faults, args.seed, folder)
        worker = lambda mode: [
            sys.executable,
            str(Path(__file__).resolve()),
            "--worker",
            mode,
            str(folder),
            "--system",
            ",".join(systems),
            "--chunk",
            str(args.chunk),
            "--loop-faults",
            str(args.loop_faults),
        ]
        wall, load0, load1 = timed_process(worker("batched"), env)
        result["numpy_batched_process"] = {
            "wall_s": round(wall, 3),
            "load_start": round(load0, 2),
            "load_end": round(load1, 2),
            "loaded": max(load0, load1) > 1.5,
            "worker": json.loads((folder / "batched.json").read_text()),
        }
        loop_wall, load0, load1 = timed_process(worker("loop"), env)
        result["numpy_per_fault_loop"] = {
            "label": "second baseline: the same NumPy/SciPy code one fault at a time "
            "in a Python loop, timed on the first --loop-faults faults and "
            "extrapolated",
            "process_wall_s": round(loop_wall, 3),
            "load_start": round(load0, 2),
            "load_end": round(load1, 2),
            "loaded": max(load0, load1) > 1.5,
            "systems": json.loads((folder / "loop.json").read_text()),
        }
        library_env = env | {"JAXTRANSFER_CACHE_DIR": str(folder / "compile_cache")}
        library_env.pop("JAX_COMPILATION_CACHE_DIR", None)
        library_command = sweep_command(
            folder / "library",
            args.faults,
            systems,
            family=args.family,
            preset=args.preset,
            seed=args.seed,
        )
        wall_lib, load0, load1 = timed_process(library_command, library_env)
        result["library_process"] = {
            "command": " ".join(["jaxtransfer", *library_command[1:-1], "<tmpdir>"]),
            "wall_s": round(wall_lib, 3),
            "load_start": round(load0, 2),
            "load_end": round(load1, 2),
            "loaded": max(load0, load1) > 1.5,
            "cache": "empty JAXTRANSFER_CACHE_DIR (cold)",
        }
        result["library_over_numpy_batched"] = round(wall_lib / wall, 3)
        result["check"] = {}
        for name in systems:
            with np.load(folder / f"numpy_{name}.npz") as data:
                ours = dict(data)
            with np.load(folder / "library" / name / "lqr" / "arrays.npz") as data:
                library = dict(data)
            with np.load(folder / f"inputs_{name}.npz") as data:
                same_faults = bool(
                    np.array_equal(data["F_A"], library["F_A"])
                    and np.array_equal(data["F_B"], library["F_B"])
                )
            with np.load(folder / f"numpy_source_{name}.npz") as data:
                source = source_fit_check(name, args.preset, args.seed, dict(data))
            result["check"][name] = {
                "same_faults": same_faults,
                "source_fit": source,
            } | agreement(ours, library)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(finish(result), indent=1) + "\n")
    print(
        f"numpy batched process {wall:.2f} s, library process {wall_lib:.2f} s",
        file=sys.stderr,
    )


if __name__ == "__main__":
    main()
