"""What a chunk program's optimised HLO is made of: its ``while`` loops and the source
lines that emit it.

Issue 44 asks for every chunk program's HLO <= 2 MB. This compiles one LQR chunk of
``--faults`` faults (as ``compile_profile.py`` builds it, persistent cache off) and
reads the optimised HLO text back:

- ``loops``: per ``while`` loop, the HLO text reachable from its body (nested loops
  are counted in their parent's too), with the jaxtransfer source lines of the
  ``while`` instruction and its ``op_name`` (the ``vmap`` levels it runs under);
- ``lines``: the HLO text of each instruction, by the innermost jaxtransfer source
  line in its stack (the HLO's ``StackFrames`` table), largest first.

    python benchmarks/hlo_anatomy.py --system pendulum --strategy all \\
        --out results/benchmarks/hlo_anatomy_pendulum.json
"""

import argparse
import collections
import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import chunk_config, provenance, report  # noqa: E402

TABLES = ("FileNames", "FunctionNames", "FileLocations", "StackFrames")


def parse(text: str):
    """``(computations, frames)``: each computation's instruction lines, and a function
    from a ``stack_frame_id`` to its ``file:line`` sites in jaxtransfer, innermost
    first."""
    tables = {name: {} for name in TABLES}
    computations, current, table = {}, None, None
    for line in text.split("\n"):
        if line in TABLES:
            table = line
            continue
        if table and re.match(r"^\d+ ", line):
            index, rest = line.split(" ", 1)
            tables[table][int(index)] = rest
            continue
        table = None
        match = re.match(r"^(?:ENTRY )?(%[\w.\-]+) ", line)
        if match and line.rstrip().endswith("{"):
            current = match.group(1)
            computations[current] = []
        elif current:
            computations[current].append(line)

    def fields(rest):
        return {k: int(v) for k, v in re.findall(r"(\w+)=(\d+)", rest)}

    files = {i: r.strip('"') for i, r in tables["FileNames"].items()}
    functions = {i: r.strip('"') for i, r in tables["FunctionNames"].items()}
    locations = {}
    for i, rest in tables["FileLocations"].items():
        f = fields(rest)
        path = files[f["file_name_id"]]
        path = path[path.rfind("jaxtransfer/") :] if "jaxtransfer/" in path else path
        locations[i] = f"{path}:{f['line']} {functions[f['function_name_id']]}"
    frames = {i: fields(r) for i, r in tables["StackFrames"].items()}

    def sites(frame: int) -> list[str]:
        out, seen = [], set()
        while frame in frames and frame not in seen:
            seen.add(frame)
            site = locations[frames[frame]["file_location_id"]]
            if site.startswith("jaxtransfer/"):
                out.append(site)
            frame = frames[frame]["parent_frame_id"]
        return out

    return computations, sites


def anatomy(text: str, top: int) -> dict:
    """The ``loops`` and ``lines`` of the module's HLO ``text`` (MB of text)."""
    computations, sites = parse(text)
    size = {name: sum(map(len, lines)) for name, lines in computations.items()}
    called = {
        name: set(
            re.findall(
                r"(?:calls|body|condition|to_apply)=(%[\w.\-]+)", "\n".join(lines)
            )
        )
        for name, lines in computations.items()
    }

    def reachable(name, seen):
        if name in computations and name not in seen:
            seen.add(name)
            for callee in called[name]:
                reachable(callee, seen)
        return seen

    def frame_of(line):
        match = re.search(r"stack_frame_id=(\d+)", line)
        return sites(int(match.group(1))) if match else []

    loops = []
    for lines in computations.values():
        for line in lines:
            match = re.search(r" while\(.*body=(%[\w.\-]+)", line)
            if match:
                op = re.search(r'op_name="([^"]+)"', line)
                loops.append(
                    {
                        "mb": round(
                            sum(size[c] for c in reachable(match.group(1), set()))
                            / 1e6,
                            3,
                        ),
                        "sites": frame_of(line)[:3],
                        "op_name": op.group(1) if op else "",
                    }
                )
    loops.sort(key=lambda row: -row["mb"])
    by_line = collections.Counter()
    for lines in computations.values():
        for line in lines:
            found = frame_of(line)
            by_line[found[0] if found else "(no jaxtransfer frame)"] += len(line)
    total = sum(size.values())
    return {
        "hlo_mb": round(len(text) / 1e6, 3),
        "instructions_mb": round(total / 1e6, 3),
        "loops": loops,
        "lines": {
            site: {"mb": round(n / 1e6, 3), "share": round(n / total, 3)}
            for site, n in by_line.most_common(top)
        },
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--system", default="pendulum")
    parser.add_argument("--strategy", default="all")
    parser.add_argument("--faults", type=int, default=512)
    parser.add_argument("--top", type=int, default=25, help="source lines to report")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    result = provenance()

    import jax
    import numpy as np

    jax.config.update("jax_enable_compilation_cache", False)
    from jaxtransfer import tasks
    from jaxtransfer.experiments import chunk_evaluator, controller
    from jaxtransfer.experiments.runner import sweep_faults

    config = chunk_config(args.system, "lqr", args.strategy, args.faults)
    env = tasks.make(config.system, config.preset)
    context = controller("lqr").context(env, config, None)
    batch = (sweep_faults(config), np.arange(args.faults, dtype=np.int32))
    compiled = chunk_evaluator(env, config).lower(context, *batch).compile()
    result |= {"system": args.system, "strategy": args.strategy, "faults": args.faults}
    result |= anatomy(compiled.as_text(), args.top)
    report(result, args.out)


if __name__ == "__main__":
    main()
