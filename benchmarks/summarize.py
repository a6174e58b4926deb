"""Write ``results/benchmarks.md`` from the JSON files of ``benchmarks/run_all.sh``.

Reads only saved results (never reruns anything). The page opens with issue 11's
targets (# / what / target / measured / met, or what bounds it), then one section per
benchmark. Every figure carries the command, commit and machine of the JSON it comes
from and the 1-minute load average at its start and end, marked **loaded** above 1.5
(``_common.LOADED``); compile, cached and warm times are kept apart, and every ratio is
against a baseline measured in the same command. A missing JSON file, or one without
the fields read here (written by an older version of its script), makes its rows say
"not measured" instead of failing.

    python benchmarks/summarize.py > results/benchmarks.md
    python benchmarks/summarize.py --dir /tmp/bench   # JSON files from elsewhere
"""

import argparse
import json
import statistics
from pathlib import Path

from _common import LOADED, ROOT

NOT_MEASURED = "not measured"


class Results:
    """The JSON files of one folder, read once each (``None`` where absent)."""

    def __init__(self, folder: Path):
        self.folder = folder
        self._cache: dict[str, dict | None] = {}

    def __call__(self, name: str) -> dict | None:
        if name not in self._cache:
            path = self.folder / f"{name}.json"
            self._cache[name] = json.loads(path.read_text()) if path.exists() else None
        return self._cache[name]


# ---- provenance and load marks ------------------------------------------------------


def _first(value):
    """The 1-minute figure of a load average (a number or ``os.getloadavg()``)."""
    if isinstance(value, (list, tuple)):
        return value[0] if value else None
    return value


def load_mark(start=None, end=None) -> str:
    """``load 0.8-1.1`` or ``load 5.3-5.8, **loaded**`` (either end above 1.5)."""
    start, end = _first(start), _first(end)
    known = [v for v in (start, end) if v is not None]
    if not known:
        return "load not recorded"
    span = "-".join(f"{v:.1f}" for v in (start, end) if v is not None)
    return f"load {span}" + (", **loaded**" if max(known) > LOADED else "")


def figure_mark(fig: dict) -> str:
    """:func:`load_mark` of one timing (``_common.figure`` or a PPO figure)."""
    if "loadavg_start" in fig or "loadavg_end" in fig:
        return load_mark(fig.get("loadavg_start"), fig.get("loadavg_end"))
    return load_mark(fig.get("load_start"), fig.get("load_end"))


def machine_text(result: dict) -> str:
    machine = result.get("machine")
    if isinstance(machine, dict):
        devices = ", ".join(machine.get("devices", [])) or "?"
        model = f"{machine['processor']}, " if machine.get("processor") else ""
        return (
            f"{model}{machine.get('cpu_count', '?')} cores, {devices}, "
            f"jax {machine.get('jax', '?')}"
        )
    return str(machine) if machine else "machine not recorded"


def commit_text(result: dict) -> str:
    machine = result.get("machine")
    commit = result.get("commit") or (
        machine.get("commit") if isinstance(machine, dict) else None
    )
    return (
        commit[:7] + ("+dirty" if commit.endswith("+dirty") else "") if commit else "?"
    )


def whole_load(result: dict) -> str:
    """The load of a whole JSON: its own start and end, else the machine's at the end."""
    machine = result.get("machine") if isinstance(result.get("machine"), dict) else {}
    start = result.get("load_start", machine.get("loadavg_start"))
    end = result.get("load_end", machine.get("loadavg_end", machine.get("loadavg")))
    return load_mark(start, end)


def host_text(result: dict) -> str:
    """The host reference timings (``_common.host_reference``), where recorded."""
    host = result.get("host_reference")
    if not isinstance(host, dict):
        return "host reference not recorded"
    text = (
        f"host reference: Python loop {host['python_loop_s']} s, "
        f"SciPy CAREs {host['scipy_care_s']} s"
    )
    if "two_processes" in host:
        text += f", {_two_processes(host)}"
    return text


def _two_processes(host: dict) -> str:
    pair = host["two_processes"]
    copies = (
        f", {pair['copy_speed_each']}x (64 MiB copies)"
        if "copy_speed_each" in pair
        else ""
    )
    return (
        f"two processes at once each at {pair['speed_each']}x the speed of one alone "
        f"(NumPy matmuls){copies}"
    )


def provenance(result: dict) -> str:
    return (
        f"`{result.get('command', '?')}` (commit {commit_text(result)}; "
        f"{machine_text(result)}; {whole_load(result)}; {host_text(result)})"
    )


def stamp(result: dict) -> str:
    """Short provenance for a cell of the target table."""
    return f"[commit {commit_text(result)}, {machine_text(result)}]"


def seconds(fig) -> str:
    """A ``_common.figure`` (or a timeout message) as ``12.3 s (load ...)``."""
    if not isinstance(fig, dict):
        return str(fig)
    return f"{fig['s']} s ({figure_mark(fig)})"


def at_size(verdict: str, measured: int, wanted: int) -> str:
    """No verdict for a figure measured at another size than the target's."""
    if measured == wanted:
        return verdict
    return f"— (measured at {measured} faults, the target is for {wanted})"


def met(value, target, higher=True) -> str:
    """``met`` / ``not met``; ``not measured`` for a missing or NaN value (a peer
    library not installed)."""
    if value is None or value != value:
        return NOT_MEASURED
    return "met" if (value >= target if higher else value <= target) else "not met"


# ---- issue 11's targets ---------------------------------------------------------------

TARGETS = (
    (
        1,
        "evaluation rollouts, every system (clipped LQR feedback, real reward, termination, state bound), library / hand-written SoA JAX, timed alternately",
        ">= 50 %",
    ),
    (
        2,
        "LQR sweep, 4 systems x 4096 faults, `--strategy none`, cold process (empty compile cache), compile included",
        "<= 15 s",
    ),
    (3, "the same sweep, warm (`run_sweep` a second time in one process)", "<= 5 s"),
    (
        4,
        "the same sweep vs NumPy/SciPy batched over faults and episodes (a fresh process); the per-fault loop as a second baseline",
        ">= 10x",
    ),
    (
        5,
        "MPC episodes (`pi_mpc`), 4096 faults, vs NumPy iLQR batched over the faults with closed-form Jacobians (warm; compile apart)",
        ">= 20x",
    ),
    (
        6,
        "both cores: `--workers 2` over one worker held to one XLA thread (and over the default one process), 4096-fault sweep (cached); `--devices 2`",
        ">= 1.6x",
    ),
    (
        7,
        "PPO, aggregate env-steps/s of a fault-batched fine-tune (SB3 config, 1024 faults)",
        ">= 100k env-steps/s",
    ),
    (
        8,
        "PPO vs SB3 at the paper's budgets, one run per system, compile included",
        ">= 30x",
    ),
    (
        9,
        "PPO vs brax PPO, same env and settings, at `num_envs` 1 and 50 (warm)",
        ">= 1.5x",
    ),
    (
        10,
        "PPO vs rejax PPO on rejax's CartPole config (4 envs x 128 steps, 4 epochs, 4 minibatches, 200k steps)",
        ">= 1.5x at the same final return",
    ),
)


def target_rollouts(results):
    soa = results("soa_rollout")
    fractions = {k: v["library_fraction_of_soa_jax"] for k, v in soa["results"].items()}
    worst = min(fractions, key=fractions.get)
    loaded = any(
        v["library"]["loaded"] or v["soa_jax"]["loaded"]
        for v in soa["results"].values()
    )
    measured = (
        f"{soa['faults']} faults x {soa['episodes']} episodes: "
        f"worst {fractions[worst]:.0%} ({worst}), median "
        f"{statistics.median(fractions.values()):.0%} of {len(fractions)} system x preset"
        f"{', **loaded**' if loaded else ''} {stamp(soa)}"
    )
    verdict = met(fractions[worst], 0.5)
    if verdict == "not met":
        loops = soa["results"][worst]["library"].get("loops", [])
        verdict += f" (library's compiled loops on {worst}: {loops})"
    return measured, at_size(verdict, soa["faults"], 4096)


def _lqr(results):
    lqr = results("lqr_sweep")
    lqr["library"]["cold"]["s"]  # an older lqr_sweep.json has no "library"
    return lqr


def _systems(lqr) -> str:
    if isinstance(lqr.get("systems"), str):  # older files keep a dict there
        return lqr["systems"]
    systems = (lqr.get("library", {}).get("command", "").split("--system ") + [""])[1]
    return systems.split(" ")[0] or "?"


def _workers(results) -> dict:
    """The JSON with the workers section: ``lqr_sweep_workers.json`` (the section run
    alone, as ``run_all.sh`` does) where there is one, else ``lqr_sweep.json``."""
    alone = results("lqr_sweep_workers")
    return alone if alone is not None else _lqr(results)


def _size(lqr) -> str:
    return f"{lqr['faults']} faults, {_systems(lqr)}"


def _lqr_verdict(lqr, verdict: str) -> str:
    everything = "temperature,spring_mass,pendulum,cartpole"
    if _systems(lqr) not in ("all", everything):
        return f"— (measured on {_systems(lqr)}, the target is for all four systems)"
    return at_size(verdict, lqr["faults"], 4096)


def _slowest_stage(lqr) -> str:
    stages = lqr.get("stages")
    if not stages:
        return "stages not profiled"
    key, row = max(stages.items(), key=lambda kv: kv[1]["per_fault_whole"]["warm_s"])
    names = [  # the stages lqr_sweep.py timed, whatever they are
        k for k, v in row.items() if isinstance(v, dict) and "warm_s" in v
        and k != "per_fault_whole"
    ]  # fmt: skip
    stage = max(names, key=lambda s: row[s]["warm_s"])
    return (
        f"slowest: {key} {row['per_fault_whole']['warm_s']} s warm, of which {stage} "
        f"{row[stage]['warm_s']} s"
    )


def target_cold(results):
    lqr = _lqr(results)
    lib = lqr["library"]
    measured = (
        f"{_size(lqr)}: cold {seconds(lib['cold'])}; cached {seconds(lib['cached'])}; no cache "
        f"{seconds(lib['no_cache'])} {stamp(lqr)}"
    )
    verdict = met(lib["cold"]["s"], 15, higher=False)
    if verdict == "not met":
        compile_s = round(lib["cold"]["s"] - lib["cached"]["s"], 1)
        verdict += (
            f" (compile ~{compile_s} s of it: cold - cached; {_slowest_stage(lqr)})"
        )
    return measured, _lqr_verdict(lqr, verdict)


def target_warm(results):
    lqr = _lqr(results)
    warm = lqr["library"]["warm"]
    verdict = met(warm["s"], 5, higher=False)
    if verdict == "not met":
        verdict += f" ({_slowest_stage(lqr)})"
    chunks = f", of which chunks {warm['chunks_s']} s" if "chunks_s" in warm else ""
    return f"{_size(lqr)}: warm {seconds(warm)}{chunks} {stamp(lqr)}", _lqr_verdict(
        lqr, verdict
    )


def target_numpy(results):
    lqr = _lqr(results)
    ratios, loop = (
        lqr["ratios_numpy_batched_over_library"],
        lqr["ratios_per_fault_loop_over_library"],
    )
    numpy = lqr["numpy"]
    measured = (
        f"{_size(lqr)}: NumPy batched {seconds(numpy['batched'])}: {ratios['cold']}x cold, "
        f"{ratios['cached']}x cached, {ratios['warm']}x warm; per-fault loop "
        f"{numpy['per_fault_loop']['extrapolated_s']} s (extrapolated): {loop['cold']}x "
        f"cold, {loop['warm']}x warm {stamp(lqr)}"
    )
    verdict = met(ratios["cold"], 10) + " (judged cold, compile included)"
    if ratios["cold"] < 10:
        verdict += f"; {_slowest_stage(lqr)}"
    return measured, _lqr_verdict(lqr, verdict)


def target_mpc(results):
    mpc = results("mpc_numpy")
    rows = mpc["systems"]
    ratios = {k: r["jax_over_numpy_batched"] for k, r in rows.items()}
    worst = min(ratios, key=ratios.get)
    cells = f"{next(iter(rows.values()))['faults']} faults: " + "; ".join(
        f"{k} {r['jax_over_numpy_batched']}x (JAX {r['jax']['s']} s + compile "
        f"{r['jax']['compile_s']} s, NumPy {r['numpy_batched']['s']} s"
        f"{', **loaded**' if r['jax']['loaded'] or r['numpy_batched']['loaded'] else ''})"
        for k, r in rows.items()
    )
    verdict = met(ratios[worst], 20)
    if verdict == "not met":
        share = rows[worst]["plan_profile"]["model_share_of_a_plan"]
        verdict += (
            f" (worst {worst}: the model calls of a plan, at their worst-case count, "
            f"take {share:.2f}x the plan's time)"
        )
    verdict = at_size(verdict, next(iter(rows.values()))["faults"], 4096)
    return f"{cells} {stamp(mpc)}", verdict


def target_cores(results):
    lqr = _workers(results)
    workers = lqr["workers"]
    devices = _lqr(results).get("devices", {})
    d1, d2 = devices.get("devices_1"), devices.get("devices_2")
    if isinstance(d1, dict) and isinstance(d2, dict):
        dev = f"{round(d1['s'] / d2['s'], 2)}x ({seconds(d2)} vs {seconds(d1)})"
    else:
        dev = f"1 device: {seconds(d1) if d1 else NOT_MEASURED}, 2: {seconds(d2) if d2 else NOT_MEASURED}"
    one_thread = workers.get("workers_1_one_thread")
    reference = (
        f"over one worker held to one XLA thread {workers['speedup_over_one_thread']}x "
        f"({seconds(one_thread)}, {one_thread['cores']} cores used); "
        if one_thread
        else "over one worker held to one XLA thread: not measured; "
    )
    measured = (
        f"{_size(lqr)}: `--workers 2` ({seconds(workers['workers_2'])}) {reference}"
        f"over the default one process {workers['speedup']}x ({seconds(workers['workers_1'])}"
        f"{_cores(workers['workers_1'])}, XLA's default intra-op threads); arrays "
        f"identical: {workers['arrays_identical']} {stamp(lqr)}; `--devices 2` at "
        f"chunk {devices.get('chunk_size', '?')}: {dev} {stamp(_lqr(results))}"
    )
    speedup = workers["speedup_over_one_thread"] if one_thread else None
    verdict = met(speedup, 1.6)
    if verdict == "not met" and "chunk_compute_s" in workers["workers_2"]:
        host = lqr.get("host_reference", {})
        pair = f"; this host: {_two_processes(host)}" if "two_processes" in host else ""
        verdict += f" ({_workers_bound(workers)}{pair})"
    return measured, _lqr_verdict(lqr, verdict)


def _workers_bound(workers: dict) -> str:
    """Chunk compute against the rest of the wall time, per run of the workers."""
    parts = []
    for label, name in (
        ("workers_1", "one process"),
        ("workers_1_one_thread", "one thread"),
        ("workers_1_one_core", "one thread pinned to one core"),
        ("workers_2", "two workers"),
    ):
        fig = workers.get(label)
        if not isinstance(fig, dict):
            continue
        outside = fig["s"] - fig["per_process_chunks_s"]
        parts.append(
            f"{name}: chunks {fig['chunk_compute_s']} s of compute in all, "
            f"{fig['per_process_chunks_s']} s a process, {outside:.1f} s of its "
            f"{fig['s']} s outside them, {fig['cores']} cores"
        )
    return "; ".join(parts)


def _cores(fig: dict) -> str:
    """``, 1.7 cores used`` where a ``run_process`` figure recorded its CPU time."""
    return f", {fig['cores']} cores used" if "cores" in fig else ""


def target_ppo_faults(results):
    faults = results("ppo_faults")
    t, prof = faults["throughput"], faults.get("profile", {})
    rate = t["env_steps_per_s"]
    measured = (
        f"{rate:,} env-steps/s warm on {t['faults']} faults ({faults['system']}, chunks "
        f"of {t['chunk_size']}, evaluation every update: {t['with_evaluation']}), "
        f"compile {t['compile_s']} s ({figure_mark(t)}) {stamp(faults)}"
    )
    verdict = met(rate, 100_000)
    if verdict == "not met" and prof:
        s, g = prof["shares"], prof["sgd_step_trace_ms"]
        total = sum(g.values()) or 1.0
        batched = next(
            (
                v
                for k, v in prof["matmul"].items()
                if k.endswith("gflops") and "batched" in k
            ),
            "?",
        )
        verdict += (
            f" (an update: SGD {s['sgd']:.0%}, shuffle {s['shuffle']:.0%}, rollout "
            f"{s['rollout']:.0%}, GAE {s['gae']:.0%}; an SGD step: the six 64^3 products "
            f"{g.get('dense_64x64x64_products', 0) / total:.0%} at "
            f"{prof['dense_products_gflops']} GFLOP/s (a batched 64^3 matmul alone "
            f"{batched}, 512^2 {prof['matmul']['512x512_gflops']}), elementwise "
            f"Adam/tanh/clip {g.get('elementwise_adam_tanh_clip', 0) / total:.0%})"
        )
    return measured, at_size(verdict, t["faults"], 1024)


def target_sb3(results):
    sb3 = results("ppo_sb3")
    cells = []
    for name, row in sb3["systems"].items():
        if "ratio_cold" not in row:
            cells.append(f"{name}: {row.get('sb3', NOT_MEASURED)}")
            continue
        extra = ", SB3 extrapolated" if row["sb3"].get("extrapolated") else ""
        cells.append(
            f"{name} {row['ratio_cold']}x cold / {row['ratio_cached']}x cached / "
            f"{row['ratio_warm']}x warm ({figure_mark(row)}{extra})"
        )
    worst = sb3.get("min_ratio_cold")
    verdict = met(worst, 30)
    timed = {k: r for k, r in sb3["systems"].items() if "ratio_cold" in r}
    if verdict == "not met" and timed:
        name = min(timed, key=lambda k: timed[k]["ratio_cold"])
        row, cold = timed[name], timed[name]["ours"]["cold"]
        verdict += (
            f" (worst {name}, cold {worst}x: our compile {cold['compile_s']} s of our "
            f"{cold['total_s']} s; at most {row['ratio_warm']}x with a free compile)"
        )
    return "; ".join(cells) + f" {stamp(sb3)}", verdict


def target_brax(results):
    peers = results("ppo_peers")
    ratios = peers["ratios"]
    pairs = {
        mine["num_envs"]: ratios.get(
            f"ours_{mine['num_envs']}env_over_brax_{mine['num_envs']}env"
        )
        for mine in peers["ours_num_envs"]
    }
    cells = "; ".join(
        f"{n} env(s): {r}x" if r is not None else f"{n} env(s): {NOT_MEASURED}"
        for n, r in pairs.items()
    )
    machine = peers.get("machine", {})
    load = load_mark(machine.get("loadavg_start"), machine.get("loadavg_end"))
    wanted = [pairs.get(1), pairs.get(50)]
    worst = None if None in wanted else min(wanted)
    verdict = met(worst, 1.5)
    if None in wanted:
        verdict += " (needs both 1 and 50 envs: `--brax-envs 1 50`)"
    elif verdict == "not met":
        verdict += f" ({_brax_bound(peers)})"
    return f"{peers['system']}: {cells} ({load}) {stamp(peers)}", verdict


def _update_cut(cut: dict, peer: str, peer_ms: float) -> str:
    """Our update against a peer's (``ppo_peers.update_breakdown``): with our SGD
    steps as they are and a rollout that cost nothing, the ratio is at most
    ``peer_ms / sgd_alone_ms``."""
    sgd = cut["sgd_alone_ms"]
    return (
        f"our update {cut['update_ms']} ms, its {cut['grad_steps']} SGD steps "
        f"{sgd} ms alone ({cut['sgd_alone_gflops']} GFLOP/s; {cut['sgd_share']:.0%} "
        f"of the update by difference), {peer}'s whole update {peer_ms:.1f} ms: at "
        f"most {peer_ms / sgd:.2f}x with our SGD and a free rollout"
    )


def _brax_bound(peers) -> str:
    """Our update's SGD share against brax's whole update, per ``num_envs``."""
    brax = {b["num_envs"]: b for b in peers["brax"] if isinstance(b, dict)}
    parts = []
    for mine in peers["ours_num_envs"]:
        cut = mine.get("update_breakdown", {})
        if "sgd_alone_ms" not in cut or mine["num_envs"] not in brax:
            continue
        brax_ms = (
            1e3 * peers["config"]["n_steps"] / brax[mine["num_envs"]]["env_steps_per_s"]
        )
        parts.append(f"{mine['num_envs']} env(s): {_update_cut(cut, 'brax', brax_ms)}")
    if not parts:
        return "no update breakdown at these envs: rerun ppo_peers.py"
    matmul = peers["matmul_512"]["gflops"]
    return "; ".join(parts) + f"; a 512^2 matmul here: {matmul:.1f} GFLOP/s"


def target_rejax(results):
    rejax = results("ppo_rejax")
    row = rejax["configs"]["issue"]
    ours = row["ours"]
    cells = [
        f"ours {ours['env_steps_per_s']:,}/s (compile {ours['compile_s']} s), return "
        f"{ours['final_return']:.0f} ({figure_mark(ours)})"
    ]
    for key in ("same_env", "own_env"):
        peer = row.get(f"rejax_{key}")
        if isinstance(peer, dict):
            cells.append(
                f"rejax ({peer['env']}) {peer['env_steps_per_s']:,}/s, return "
                f"{peer['final_return']:.0f}: {row[f'ratio_warm_{key}']}x warm, "
                f"{row[f'ratio_cold_{key}']}x cold"
            )
        elif peer is not None:
            cells.append(f"rejax ({key}): {peer}")
    verdict = met(row.get("ratio_warm_same_env"), 1.5)
    if verdict != NOT_MEASURED:
        verdict += " (like for like: rejax on the same env, warm"
        cut, peer = ours.get("update_breakdown", {}), row.get("rejax_same_env")
        if (
            verdict.startswith("not met")
            and "sgd_alone_ms" in cut
            and isinstance(peer, dict)
        ):
            peer_ms = 1e3 * cut["rollout_size"] / peer["env_steps_per_s"]
            verdict += f"; {_update_cut(cut, 'rejax', peer_ms)}"
        verdict += ")"
    return "; ".join(cells) + f" {stamp(rejax)}", verdict


TARGET_ROWS = {
    1: target_rollouts,
    2: target_cold,
    3: target_warm,
    4: target_numpy,
    5: target_mpc,
    6: target_cores,
    7: target_ppo_faults,
    8: target_sb3,
    9: target_brax,
    10: target_rejax,
}


def guarded(fn, *args) -> tuple[str, str]:
    """``fn(*args)``, or ``("not measured", why)`` where its JSON is absent or older."""
    try:
        return fn(*args)
    except TypeError as error:  # a JSON file absent: its loader returned None
        if "NoneType" not in str(error):
            raise
        return NOT_MEASURED, "—"
    except KeyError as error:
        return NOT_MEASURED, f"its JSON lacks {error} (an older script's): rerun"


def targets_section(results) -> list[str]:
    lines = [
        "## Issue 11 targets",
        "",
        "| # | what | target | measured | met, or what bounds it |",
        "|---|---|---|---|---|",
    ]
    for number, what, target in TARGETS:
        measured, verdict = guarded(TARGET_ROWS[number], results)
        lines.append(f"| {number} | {what} | {target} | {measured} | {verdict} |")
    return [*lines, ""]


def also_scaling(results):
    lqr = _lqr(results)
    scaling = lqr["scaling"]
    faults = ", ".join(f"{k}: {v} s" for k, v in scaling["faults"].items())
    episodes = ", ".join(
        f"{k} steps: {v} s" for k, v in scaling["episode_length"].items()
    )
    return (
        f"warm, {_systems(lqr)}, by faults: {faults}; spring by episode length ({lqr['faults']} "
        f"faults): {episodes} ({figure_mark(scaling)}) {stamp(lqr)}"
    )


def also_memory(results):
    lqr = _lqr(results)
    memory = lqr["memory"]
    rows = ", ".join(
        f"chunk {k}: {v['peak_rss_mb']} MiB" for k, v in memory["by_chunk_size"].items()
    )
    return (
        f"LQR ({memory['system']}, {memory['faults']} faults): "
        f"{memory['rss_mb_per_1000_faults_in_a_chunk']} MiB per 1000 faults of a chunk "
        f"({rows}; {memory['note']}) {stamp(lqr)}"
    )


def also_ppo_memory(results):
    faults = results("ppo_faults")
    rss = faults["sweep_rss"]
    runs = ", ".join(
        f"{r['faults']} faults: {r.get('peak_rss_mib')} MiB" for r in rss["runs"]
    )
    return (
        f"PPO ({faults['system']}): {rss['mib_per_1000_faults']} MiB per 1000 faults "
        f"(+ {rss['mib_base']} MiB base; {runs}) {stamp(faults)}"
    )


def also_section(results) -> list[str]:
    lines = [
        "## Issue 11, also: scaling and memory",
        "",
        "| what | measured |",
        "|---|---|",
    ]
    for what, fn in (
        ("LQR sweep time vs faults and episode length", also_scaling),
        ("peak RSS per 1000 faults, LQR sweep", also_memory),
        ("peak RSS per 1000 faults, PPO sweep", also_ppo_memory),
    ):
        measured, _ = guarded(lambda r, f=fn: (f(r), ""), results)
        lines.append(f"| {what} | {measured} |")
    lines.append("| GPU | not measured (no GPU on the development machine) |")
    return [*lines, ""]


# ---- one section per benchmark ------------------------------------------------------


def soa_section(soa: dict) -> list[str]:
    lines = [
        "## Evaluation rollouts against hand-written structure-of-arrays rollouts (`soa_rollout.py`)",
        "",
        f"{provenance(soa)}; {soa['faults']} faults x {soa['episodes']} episodes, "
        f"median of {soa['repeats']} warm calls.",
        "",
        "| system/preset | library M env-steps/s (compile s) | SoA JAX (compile s) | SoA NumPy | library / SoA JAX | load |",
        "|---|---|---|---|---|---|",
    ]
    for key, row in soa["results"].items():
        lib, jax_, np_ = row["library"], row["soa_jax"], row["soa_numpy"]
        lines.append(
            f"| {key} | {lib['msteps_per_s']} ({lib['compile_s']}) | "
            f"{jax_['msteps_per_s']} ({jax_['compile_s']}) | {np_['msteps_per_s']} | "
            f"{row['library_fraction_of_soa_jax']:.0%} | {figure_mark(lib)} |"
        )
    return [*lines, ""]


def stages_once_section(result: dict) -> list[str]:
    lines = [
        "## Each vector-field evaluation computed once, or repeated (`stages_once.py`)",
        "",
        f"{provenance(result)}; the library's evaluation rollout, {result['faults']} "
        f"faults x {result['episodes']} episodes, median of {result['repeats']} warm "
        "calls, the two timed alternately; the library computes the stages once from "
        f"{result['stages_once_from']} states. Episodes outside rtol 1e-4: on the timed "
        "inputs, and with the initial states one ulp off (the chaos level).",
        "",
        "| system/preset | repeated M env-steps/s | once | once / repeated | loops a "
        "step (repeated -> once) | library | episodes moved | chaos level | load |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for key, row in result["results"].items():
        loops = [
            row[k]["loops"][0]["fusions"] if row[k]["loops"] else "?"
            for k in ("repeated", "once")
        ]
        check = row["check"]
        moved = 1 - check["timed_inputs"]["returns_within_rtol_1e-4"]
        chaos = 1 - check["repeated_vs_itself_x0_plus_1ulp"]["returns_within_rtol_1e-4"]
        lines.append(
            f"| {key} | {row['repeated']['msteps_per_s']} | {row['once']['msteps_per_s']} "
            f"| {row['once_over_repeated']}x | {loops[0]} -> {loops[1]} | "
            f"{row['library_default']} | {moved:.2%} | {chaos:.2%} | {figure_mark(row)} |"
        )
    return [*lines, ""]


def compile_section(result: dict) -> list[str]:
    spacecraft = any(key.startswith("spacecraft/") for key in result["profiles"])
    faults = " (the spacecraft's: actuator faults)" if spacecraft else ""
    lines = [
        "## What a cold process pays before the first result (`compile_profile.py`)",
        "",
        f"{provenance(result)}; one LQR chunk of {result['faults']} diagonal faults per "
        f"system{faults}{_config_note(result)}, a fresh "
        "process each, persistent compilation cache off. Tracing (lower) is paid by "
        "every process, cached or not; the cache saves the XLA compile. Target (issue "
        "44): every chunk program's optimised HLO <= 2 MB.",
        "",
        "| system/strategy | process s | import s | context s | lower s | XLA compile s "
        "| first run s | warm s | StableHLO MB | HLO MB | while loops | peak RSS MB "
        "| load |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for key, row in result["profiles"].items():
        if "error" in row:
            lines.append(f"| {key} | failed: {row['error']} |" + " |" * 11)
            continue
        cells = [row[k] for k in ("s", "import_s", "context_s", "lower_s", "compile_s")]
        cells += [row[k] for k in ("first_run_s", "warm_s")]
        cells += [f"{row['stablehlo_mb']:.2f}", f"{row['hlo_mb']:.2f}"]
        cells += [row["while_loops"], row.get("peak_rss_mb", "not recorded")]
        cells += [figure_mark(row)]
        lines.append(f"| {key} | " + " | ".join(map(str, cells)) + " |")
    for strategy in dict.fromkeys(k.split("/")[1] for k in result["profiles"]):
        rows = [
            r
            for k, r in result["profiles"].items()
            if k.endswith("/" + strategy) and "error" not in r
        ]
        total = {
            k: sum(r[k] for r in rows) for k in ("context_s", "lower_s", "compile_s")
        }
        lines += [
            "",
            f"`--strategy {strategy}`, summed over {len(rows)} systems: context "
            f"{total['context_s']:.1f} s, tracing {total['lower_s']:.1f} s, XLA compile "
            f"{total['compile_s']:.1f} s, before any fault is evaluated.",
        ]
    return [*lines, ""]


def _config_note(result: dict) -> str:
    config = result.get("config") or {}
    settings = ", ".join(f"`{k}={json.dumps(v)}`" for k, v in config.items())
    return f" ({settings})" if settings else ""


def _workers_line(w: dict) -> str:
    def run(label):
        fig = w.get(label)
        return seconds(fig) + _cores(fig) if isinstance(fig, dict) else NOT_MEASURED

    return (
        f"Workers (`{w['command']}`): 1: {run('workers_1')}; 1 held to one XLA "
        f"thread: {run('workers_1_one_thread')}; that pinned to one core: "
        f"{run('workers_1_one_core')}; 2: {run('workers_2')}, {w['speedup']}x over the "
        f"first; arrays identical: {w['arrays_identical']}."
    )


def workers_section(result: dict) -> list[str]:
    return [
        "## Both cores: the LQR sweep's workers (`lqr_sweep.py`, workers section alone)",
        "",
        provenance(result),
        "",
        _workers_line(result["workers"]),
        "",
    ]


def lqr_section(lqr: dict) -> list[str]:
    lib = lqr["library"]
    lines = [
        "## The LQR sweep against NumPy (`lqr_sweep.py`)",
        "",
        provenance(lqr),
        "",
        f"`{lib['command']}`:",
        "",
        "| run | s | peak RSS (MiB) | load |",
        "|---|---|---|---|",
    ]
    for key in ("cold", "cached", "no_cache", "warm"):
        fig = lib[key]
        lines.append(
            f"| {key} | {fig['s']} | {fig.get('peak_rss_mb', '—')} | {figure_mark(fig)} |"
        )
    numpy = lqr["numpy"]
    lines += [
        f"| NumPy batched (fresh process) | {numpy['batched']['s']} | "
        f"{numpy['batched']['peak_rss_mb']} | {figure_mark(numpy['batched'])} |",
        f"| NumPy per-fault loop (second baseline, extrapolated) | "
        f"{numpy['per_fault_loop']['extrapolated_s']} | — | "
        f"{figure_mark(numpy['per_fault_loop'])} |",
        "",
        f"NumPy batched / library: {lqr['ratios_numpy_batched_over_library']}; per-fault "
        f"loop / library: {lqr['ratios_per_fault_loop_over_library']}.",
        "",
        "Cross-check against the library's arrays (fraction of faults whose mean return "
        "agrees within 1 %):",
        "",
    ]
    for name, check in numpy["check_against_library"].items():
        cells = ", ".join(
            f"{p} {v:.0%}" for p, v in check["mean_return_within_1pct"].items()
        )
        lines.append(f"- {name}: {cells}")
    lines.append("")
    if "stages" in lqr:
        lines += [
            "Stages of the LQR `per_fault`, each jitted alone, warm s on all faults:",
            "",
            "| system/preset | buffer rollouts | fit | transforms | LQR designs | evaluation (M env-steps/s) | diagnostics | whole (first call) | load |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for key, row in lqr["stages"].items():
            ev = row["evaluation"]
            lines.append(
                f"| {key} | {row['buffer_rollouts']['warm_s']} | {row['fit']['warm_s']} | "
                f"{row['transforms']['warm_s']} | {row['lqr_designs']['warm_s']} | "
                f"{ev['warm_s']} ({ev['env_steps_per_s_M']}) | {row['diagnostics']['warm_s']} | "
                f"{row['per_fault_whole']['warm_s']} ({row['per_fault_whole']['first_call_s']}) "
                f"| {figure_mark(row)} |"
            )
        lines.append("")
    if "workers" in lqr:
        lines += [_workers_line(lqr["workers"]), ""]
    if "devices" in lqr:
        d = lqr["devices"]
        cells = ", ".join(
            f"{k}: {seconds(v)}" for k, v in d.items() if k.startswith("devices_")
        )
        lines += [
            f"Devices ({d.get('system')}, chunk {d.get('chunk_size')}): {cells}.",
            "",
        ]
    if "strategies" in lqr:
        lines += [_strategies_line(lqr["strategies"]), ""]
    return lines


def lqr_none_section(result: dict) -> list[str]:
    """Issue 44's row: :func:`lqr_section` of the library and NumPy runs alone."""
    lines = lqr_section(result)
    lines[0] = (
        "## Issue 44's LQR sweep: 4 systems x 4096 faults, `--strategy none`, against "
        "NumPy (`lqr_sweep.py`, library and NumPy sections alone)"
    )
    return [*lines[:2], "Targets: cold <= 25 s, cached <= 12 s.", "", *lines[2:]]


def _strategies_line(st: dict) -> str:
    return (
        f"Safe-adaptation strategies, issue 12's cost (`{st['command']}`; target: "
        f"all <= 2x none): cold {seconds(st['none_cold'])} none vs "
        f"{seconds(st['all_cold'])} all ({st['ratio']['cold']}x); cached "
        f"{seconds(st['none_cached'])} vs {seconds(st['all_cached'])} "
        f"({st['ratio']['cached']}x)."
    )


def strategies_section(result: dict) -> list[str]:
    flags = result["strategies"]["command"].split("--strategy none|all")[-1].strip()
    settings = f"with `{flags}`" if flags else "at the defaults"
    return [
        f"## The strategies' cost {settings} (`lqr_sweep.py`, strategies section "
        "alone)",
        "",
        provenance(result),
        "",
        _strategies_line(result["strategies"]),
        "",
    ]


def numpy_sweep_section(result: dict) -> list[str]:
    batched, library = result["numpy_batched_process"], result["library_process"]
    return [
        "## The issue's NumPy reference (`numpy_sweep.py`)",
        "",
        provenance(result),
        "",
        f"{result['faults']} {result['family']} faults, {result['preset']} preset: NumPy "
        f"batched process {batched['wall_s']} s ({figure_mark(batched)}); "
        f"`{library['command']}` cold {library['wall_s']} s ({figure_mark(library)}); "
        f"library / NumPy {result['library_over_numpy_batched']} (the issue's reference: "
        "NumPy at most 5.9 s for the spring).",
        "",
        *(
            f"- {name}: mean return within 1 % of the library's on "
            + ", ".join(
                f"{p} {check[p]['mean_return_within_1pct']:.0%}"
                for p in check
                if isinstance(check[p], dict) and "mean_return_within_1pct" in check[p]
            )
            + " of the faults"
            for name, check in result["check"].items()
        ),
        "",
    ]


def mpc_numpy_section(result: dict) -> list[str]:
    lines = [
        "## MPC against NumPy batched over faults (`mpc_numpy.py`)",
        "",
        provenance(result),
        "",
        "| system | faults | JAX s (compile s) | NumPy batched s | per-fault FD s (extrapolated) | JAX / NumPy batched | JAX / per-fault FD | returns within 1 % | model calls / plan time | load |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in result["systems"].items():
        lines.append(
            f"| {name} | {r['faults']} | {r['jax']['s']} ({r['jax']['compile_s']}) | "
            f"{r['numpy_batched']['s']} | {r['numpy_per_fault_fd']['s']} | "
            f"{r['jax_over_numpy_batched']}x | {r['jax_over_per_fault_fd']}x | "
            f"{r['returns_within_1pct']:.0%} | {r['plan_profile']['model_share_of_a_plan']:.2f}x "
            f"| {figure_mark(r['jax'])} |"
        )
    return [*lines, ""]


def mpc_section(result: dict) -> list[str]:
    lines = [
        "## MPC episodes against the per-fault NumPy loop with finite differences (`mpc_throughput.py`)",
        "",
        provenance(result),
        "",
        "| system | faults | compile (s) | JAX episodes/s | NumPy episodes/s | ratio |",
        "|---|---|---|---|---|---|",
    ]
    for row in result["systems"]:
        lines.append(
            f"| {row['system']} | {row['faults']} | {row['compile_s']} | "
            f"{row['episodes_per_s']} | {row['numpy_episodes_per_s']} | {row['speedup']}x |"
        )
    return [*lines, ""]


def ppo_section(result: dict) -> list[str]:
    lines = [
        "## PPO training throughput (`ppo_throughput.py`)",
        "",
        provenance(result),
        "",
        "| seeds | env steps | compile (s) | run (s, median) | env-steps/s |",
        "|---|---|---|---|---|",
    ]
    for row in result["ours"]:
        lines.append(
            f"| {row['seeds']} | {row['env_steps']} | {row['compile_s']} | "
            f"{row['run_s_median']} | {row['env_steps_per_s']:.0f} |"
        )
    return [*lines, ""]


def peers_section(result: dict) -> list[str]:
    lines = [
        "## PPO against Stable-Baselines3 and brax (`ppo_peers.py`)",
        "",
        provenance(result),
        "",
    ]
    for key in ("ratios", "summary", "flops"):
        if key in result:
            lines += [f"- {key}: `{json.dumps(result[key])}`"]
    return [*lines, ""]


def ppo_sources_section(results) -> list[str]:
    lines = []
    for name in ("ppo_faults", "ppo_sb3", "ppo_rejax"):
        result = results(name)
        if result is not None:
            lines.append(f"- `{name}.py`: {provenance(result)}")
    if not lines:
        return []
    return [
        "## PPO targets 7-10: sources",
        "",
        "See the target table above.",
        "",
        *lines,
        "",
    ]


def reproduce_section() -> list[str]:
    lines = ["## Wall time of `jaxtransfer reproduce`", ""]
    for folder in ("paper", "paper_full_budget"):
        for table in ("lqr", "mpc", "rl_known"):
            path = ROOT / "results" / folder / f"{table}.json"
            if path.exists():
                result = json.loads(path.read_text())
                lines.append(
                    f"- `{result['command']}` ({folder}/{table}): {result['wall_time_s']} s"
                )
    return [*lines, ""]


def default_sweep_section(result: dict) -> list[str]:
    """Issue 44: the default ``jaxtransfer sweep``, cold and warm."""
    lines = [
        "## The default sweep, cold and warm (`default_sweep.py`)",
        "",
        f"{provenance(result)}; `jaxtransfer sweep` with no options (five systems, "
        "LQR, every strategy, 1024 faults), from the checkout "
        f"`{result['source']}` (commit {result.get('source_commit', 'not recorded')}), "
        "a fresh process and `--out` each. Targets: cold <= 180 s, warm <= 60 s.",
        "",
        "| run | s | cores | peak RSS MiB | chunk compute s by system | met | load |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, run in result["runs"].items():
        chunks = ", ".join(f"{k} {v}" for k, v in run["chunk_compute_s"].items())
        target = {"cold": 180.0, "warm": 60.0}[name]
        lines.append(
            f"| {name} | {run['s']} | {run['cores']} | {run['peak_rss_mb']} | {chunks} "
            f"| {met(run['s'], target, higher=False)} | {figure_mark(run)} |"
        )
    return [*lines, ""]


def lapack_inline_section(result: dict) -> list[str]:
    """Issue 44: what the LAPACK guard costs, and the hang it prevents."""
    lines = [
        "## The LAPACK guard's cost (`lapack_inline.py`)",
        "",
        f"{provenance(result)}; a fresh process per mode, compile cache off. "
        "`guarded`: the library (batched LAPACK calls lowered as loops over "
        "sub-batches under jaxlib's split); `plain`: jax's own lowering; "
        "`one_thread`: XLA's pool held to one thread (`NPROC=1`), where jaxlib runs "
        "every batch inline.",
        "",
        "| program/mode | lower s | compile s | StableHLO MB | first call s | warm s "
        "| load |",
        "|---|---|---|---|---|---|---|",
    ]
    for program, modes in result["programs"].items():
        for mode, row in modes.items():
            if row["hung"]:
                lines.append(
                    f"| {program}/{mode} | hung: no result within {row['timeout_s']:.0f} "
                    "s | | | | | |"
                )
                continue
            cells = [row[k] for k in ("lower_s", "compile_s", "stablehlo_mb")]
            cells += [row["first_call_s"], row["warm_s"], figure_mark(row)]
            lines.append(f"| {program}/{mode} | " + " | ".join(map(str, cells)) + " |")
    return [*lines, ""]


def suite_profile_section(result: dict) -> list[str]:
    """Issue 44: the test suite's time, and how much of it is JAX compiling."""
    totals = result["totals_s"]
    lines = [
        "## The test suite's time (`suite_profile.py`)",
        "",
        f"{provenance(result)}; `{result['pytest']}`: {result['last_line']} in "
        f"{result['suite_wall_s']} s of wall time (target <= 360 s), "
        f"{totals.get('test_s', 0)} s of test time over both workers, of which JAX "
        f"traced for {totals.get('trace_s', 0)} s, lowered for "
        f"{totals.get('lower_s', 0)} s and compiled for {totals.get('compile_s', 0)} "
        "s in the workers' own processes (CLI subprocesses not counted).",
        "",
        "| slowest tests | s | trace s | lower s | XLA compile s |",
        "|---|---|---|---|---|",
    ]
    for name, row in result["slowest"].items():
        cells = [row.get(k, 0.0) for k in ("test_s", "trace_s", "lower_s", "compile_s")]
        lines.append(f"| `{name}` | " + " | ".join(f"{c:.1f}" for c in cells) + " |")
    return [*lines, ""]


def hlo_anatomy_section(result: dict) -> list[str]:
    """Issue 44: the while loops and source lines that make a chunk program's HLO."""
    lines = [
        "## What a chunk program's HLO is made of (`hlo_anatomy.py`)",
        "",
        f"{provenance(result)}; the LQR chunk of {result['faults']} faults, "
        f"{result['system']}, `--strategy {result['strategy']}`: "
        f"{result['hlo_mb']} MB of optimised HLO, {len(result['loops'])} while loops "
        "(a loop's MB counts what its body reaches, nested loops included).",
        "",
        "| while loop (vmap levels) | MB | source |",
        "|---|---|---|",
    ]
    for loop in result["loops"]:
        if loop["mb"] >= 0.05:
            site = loop["sites"][0] if loop["sites"] else ""
            lines.append(f"| `{loop['op_name']}` | {loop['mb']} | `{site}` |")
    lines += ["", "| source line | MB | share |", "|---|---|---|"]
    for site, row in result["lines"].items():
        lines.append(f"| `{site}` | {row['mb']} | {row['share']:.1%} |")
    return [*lines, ""]


SECTIONS = (
    ("suite_profile", suite_profile_section),
    ("default_sweep", default_sweep_section),
    ("default_sweep_before_run_candidates", default_sweep_section),
    ("lapack_inline", lapack_inline_section),
    ("soa_rollout", soa_section),
    ("stages_once", stages_once_section),
    ("lqr_sweep", lqr_section),
    ("lqr_sweep_none", lqr_none_section),
    ("lqr_sweep_workers", workers_section),
    ("lqr_sweep_strategies_default", strategies_section),
    ("lqr_sweep_strategies_forecast5", strategies_section),
    ("lqr_sweep_strategies_forecast10", strategies_section),
    ("compile_profile", compile_section),
    ("compile_profile_before_run_candidates", compile_section),
    ("compile_profile_refine_one_loop", compile_section),
    ("hlo_anatomy_pendulum", hlo_anatomy_section),
    ("compile_profile_forecast5", compile_section),
    ("numpy_sweep", numpy_sweep_section),
    ("mpc_numpy", mpc_numpy_section),
    ("mpc_throughput", mpc_section),
    ("ppo_throughput", ppo_section),
    ("ppo_peers", peers_section),
)


def render(folder: Path) -> str:
    results = Results(folder)
    lines = [
        "# Benchmarks",
        "",
        "Generated by `bash benchmarks/run_all.sh` (`python benchmarks/summarize.py`) "
        "from `results/benchmarks/*.json`. Medians over repeats; every ratio is against "
        "a baseline run in the same command; compile, cached and warm times apart; "
        f"**loaded**: a 1-minute load average above {LOADED} at the start or end of the "
        "timing.",
        "",
        *targets_section(results),
        *also_section(results),
    ]
    for name, section in SECTIONS:
        result = results(name)
        if result is None:
            lines += [f"## `{name}.json`", "", f"{NOT_MEASURED} (no such file).", ""]
            continue
        try:
            lines += section(result)
        except KeyError as error:
            lines += [
                f"## `{name}.json`",
                "",
                f"{NOT_MEASURED}: `{name}.json` ({provenance(result)}) lacks {error}; "
                "it was written by an older version of the script: rerun it.",
                "",
            ]
    lines += ppo_sources_section(results)
    lines += reproduce_section()
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--dir",
        type=Path,
        default=ROOT / "results" / "benchmarks",
        help="the folder of the benchmarks' JSON files",
    )
    args = parser.parse_args()
    print(render(args.dir))


if __name__ == "__main__":
    main()
