"""Where a sweep chunk program's StableHLO operations come from, by source line.

Issue 11's compile times grow with the size of the lowered program; this counts its
operations by the package's source lines on their call stack (the first three in
file order), so that the lines that unroll most are seen. It traces and lowers only (no
XLA compile):

    python benchmarks/hlo_sources.py --system spacecraft --strategy none --top 25
"""

import argparse
import collections
import re
import sys
from pathlib import Path

import numpy as np

from jaxtransfer import tasks
from jaxtransfer.experiments import chunk_evaluator, controller
from jaxtransfer.experiments.runner import sweep_faults

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import chunk_config  # noqa: E402

_LOC = re.compile(r"^#(loc\d+) = loc\((.*)\)$", re.M)
_FRAME = re.compile(r'"[^"]*jaxtransfer/([^"]*)":(\d+)')
_OP = re.compile(r"stablehlo\.(\w+).* loc\(#(loc\d+)\)")


def sources(text: str) -> collections.Counter:
    """``{(file:line, ...): operations}`` of a StableHLO module printed with debug
    info."""
    locs = dict(_LOC.findall(text))

    def frames(ref: str, depth: int = 0) -> list[tuple[str, str]]:
        body = locs.get(ref, "")
        out = _FRAME.findall(body)
        if depth < 40:
            for inner in re.findall(r"#(loc\d+)", body):
                out += frames(inner, depth + 1)
        return out

    count = collections.Counter()
    for _, ref in _OP.findall(text):
        lines = sorted({f"{f}:{n}" for f, n in frames(ref)})
        count[tuple(lines[:3])] += 1
    return count


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--system", default="spacecraft")
    parser.add_argument("--controller", default="lqr")
    parser.add_argument("--strategy", default="none")
    parser.add_argument("--faults", type=int, default=2)
    parser.add_argument("--top", type=int, default=25)
    args = parser.parse_args()
    config = chunk_config(args.system, args.controller, args.strategy, args.faults)
    env = tasks.make(config.system, config.preset)
    context = controller(args.controller).context(env, config, None)
    batch = (sweep_faults(config), np.arange(args.faults, dtype=np.int32))
    lowered = chunk_evaluator(env, config).lower(context, *batch)
    count = sources(lowered.as_text(debug_info=True))
    print(f"{sum(count.values())} operations; the {args.top} largest sources:")
    for lines, ops in count.most_common(args.top):
        print(f"{ops:7d}  {', '.join(lines) or '(no package line)'}")


if __name__ == "__main__":
    main()
