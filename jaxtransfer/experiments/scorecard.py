"""The safe-adaptation targets, cell by cell: every strategy sweep below the folders
given, its ``selected`` against each target of docs/safety.md, as a Markdown table
(``--out FILE`` writes it, else it is printed):

    python -m jaxtransfer.experiments.scorecard results/sweeps/safe_adaptation_per_fault
    python -m jaxtransfer.experiments.scorecard --out results/sweeps/scorecard.md \\
        results/sweeps/safe_adaptation* results/sweeps/*_gate_check

It reads each finished sweep's ``README.md`` (the command that made it, parsed as the
CLI parses it) and each cell's ``summary.json``; it recomputes nothing. The run-time
target (the strategies at most 2x a classical sweep) is a benchmark's, not a cell's
(docs/safety.md, "The forecast's cost").
"""

import argparse
import dataclasses
import json
import re
import shlex
import sys
from pathlib import Path

from jaxtransfer.experiments.config import SweepConfig
from jaxtransfer.experiments.safety import HARM_TARGET

GAIN = 0.9
"""``selected`` is harmful on at most ``safety.HARM_TARGET`` of the faults (with a
one-episode buffer), keeps at least this mean share of the hindsight-best candidate's gain ..."""
KEEP = 0.05
"""... keeps ``pi_s`` on at most this share of the faults where a candidate beats it ..."""
SPEARMAN = 0.9
"""... every candidate's forecast ranks its realised jumpstart at least this well ..."""
COVERAGE = (0.85, 0.95)
"""... and every candidate's 90 % interval covers the realised return this often."""
OVER_PLAIN = 0.15
"""On ``rotation_scale_random`` (LQR), ``selected``'s positive rate beats ``plain``'s
by this much, with no rise in harmful rate."""
PLAIN = "transfer_identified"
"""The ``plain`` candidate as every controller's classical policies name it."""


@dataclasses.dataclass(frozen=True)
class Cell:
    """One system and controller of a strategy sweep: its settings and its summary."""

    sweep: str
    config: SweepConfig
    summary: dict

    def misses(self) -> list[str]:
        """The targets this cell misses (short names)."""
        s, missed = self.summary["strategies"], []
        if s["selected_vs_source"]["harmful"]["rate"] > HARM_TARGET:
            missed.append("harm")
        if self.gain() is not None and self.gain() < GAIN:
            missed.append("gain")
        keep = s["keeps_pi_s_where_a_candidate_is_better"]["rate"]
        if keep is not None and keep > KEEP:  # None: no fault had a better candidate
            missed.append("keep")
        spearman = self.spearman()
        if spearman is not None and spearman[0] < SPEARMAN:
            missed.append("spearman")
        low, high = self.coverage()
        if low < COVERAGE[0] or high > COVERAGE[1]:
            missed.append("coverage")
        if self.rotation_target() and not self.beats_plain():
            missed.append("over plain")
        return missed

    def gain(self) -> float | None:
        """The mean captured gain (``None``: no fault had a better candidate)."""
        return self.summary["strategies"]["captured_gain"]["mean"]

    def spearman(self) -> tuple[float, str] | None:
        """The lowest forecast Spearman correlation and its candidate (``None``: no
        candidate had enough faults outside the tie band)."""
        pairs = [
            (f["spearman_jumpstart"], name)
            for name, f in self.summary["strategies"]["forecasts"].items()
            if f["spearman_jumpstart"] is not None
        ]
        return min(pairs) if pairs else None

    def coverage(self) -> tuple[float, float]:
        """The lowest and highest coverage of the candidates' intervals."""
        rates = [
            f["coverage"]["rate"]
            for f in self.summary["strategies"]["forecasts"].values()
        ]
        return min(rates), max(rates)

    def over_plain(self) -> float:
        """``selected``'s positive rate less ``plain``'s."""
        versus = self.summary["versus_source"]
        plain = versus[PLAIN]["positive"]["rate"]
        return versus["selected"]["positive"]["rate"] - plain

    def rotation_target(self) -> bool:
        """Whether the over-plain target applies (LQR on ``rotation_scale_random``)."""
        c = self.config
        return c.controller == "lqr" and c.family == "rotation_scale_random"

    def beats_plain(self) -> bool:
        """Whether ``selected`` meets the over-plain target."""
        versus = self.summary["versus_source"]
        plain = versus[PLAIN]["harmful"]["rate"]
        harmful = versus["selected"]["harmful"]["rate"]
        return self.over_plain() >= OVER_PLAIN and harmful <= plain


def sweep_command(readme: Path) -> list[str] | None:
    """The ``sweep ...`` arguments that made a sweep folder, from its ``README.md``
    (``None``: not a sweep's README)."""
    made = re.search(r"Command: `jaxtransfer (sweep [^`]*)`", readme.read_text())
    return shlex.split(made.group(1)) if made else None


def cells(folders: list[Path]) -> list[Cell]:
    """Every cell with strategies of the finished sweeps below ``folders``, in path
    order."""
    from jaxtransfer import cli
    from jaxtransfer.sweep_command import sweep_configs

    found = []
    for readme in sorted({r for f in folders for r in f.glob("**/README.md")}):
        argv = sweep_command(readme)
        if argv is None:
            continue
        for config in sweep_configs(cli._parser().parse_args(argv)):
            path = readme.parent / config.system / config.controller / "summary.json"
            summary = json.loads(path.read_text()) if path.exists() else {}
            if "strategies" in summary:
                found.append(Cell(str(readme.parent), config, summary))
    return found


def _number(value: float | None) -> str:
    return "–" if value is None else f"{value:.3f}"


def _rule(head: str) -> str:
    """The Markdown separator row under the table header ``head``."""
    return "|" + "---|" * (head.count(" | ") + 1)


def _rate(block: dict) -> str:
    if block["rate"] is None:
        return "–"
    low, high = block["ci"]
    return f"{100 * block['rate']:.2f} [{100 * low:.2f}, {100 * high:.2f}]"


def table(found: list[Cell]) -> str:
    """The Markdown table of ``found``: one row a cell, its settings, ``selected``'s
    measures (rates in %, 95 % bootstrap intervals over faults) and the targets it
    misses."""
    head = (
        "| sweep | system | controller | preset | seed | buffer episodes | states | "
        "margin | faults | harmful % | positive − plain (points) | captured gain | "
        "keeps π_s % | worst Spearman | coverage % | misses |"
    )
    rows = [head, _rule(head)]
    for cell in found:
        c, s = cell.config, cell.summary["strategies"]
        spearman = cell.spearman()
        low, high = cell.coverage()
        rows.append(
            f"| {cell.sweep} | {c.system} | {c.controller} | {c.preset} | {c.seed} "
            f"| {c.buffer_episodes} | {'per fault' if c.states_per_fault else 'shared'} "
            f"| {c.gate_margin:g} | {cell.summary['faults']} "
            f"| {_rate(s['selected_vs_source']['harmful'])} "
            f"| {100 * cell.over_plain():+.1f} | {_number(cell.gain())} "
            f"| {_rate(s['keeps_pi_s_where_a_candidate_is_better'])} "
            f"| {'–' if spearman is None else f'{spearman[0]:.3f} ({spearman[1]})'} "
            f"| {100 * low:.1f}–{100 * high:.1f} | {', '.join(cell.misses()) or '–'} |"
        )
    return "\n".join(rows) + "\n"


def worst_by_design(found: list[Cell]) -> str:
    """The Markdown table of the worst cell of each design (the sweeps of one parent
    folder, by fault family): the highest harmful rate and keep rate, the lowest
    captured gain and Spearman, the coverage's range, and the cells that meet every
    target."""
    designs: dict[tuple, list[Cell]] = {}
    for cell in found:
        key = (str(Path(cell.sweep).parent), cell.config.family)
        designs.setdefault(key, []).append(cell)
    head = (
        "| design | family | controllers | presets | seeds | cells | harmful % | "
        "captured gain | keeps π_s % | worst Spearman | coverage % | meet every target |"
    )
    rows = [head, _rule(head)]
    for (design, family), group in sorted(designs.items()):
        s = [c.summary["strategies"] for c in group]
        harm = max(x["selected_vs_source"]["harmful"]["rate"] for x in s)
        keeps = [x["keeps_pi_s_where_a_candidate_is_better"]["rate"] for x in s]
        keep = max((k for k in keeps if k is not None), default=None)
        gains = [c.gain() for c in group if c.gain() is not None]
        ranks = [r[0] for r in map(Cell.spearman, group) if r is not None]
        lowest = lambda values: _number(min(values) if values else None)  # noqa: E731
        low = min(c.coverage()[0] for c in group)
        high = max(c.coverage()[1] for c in group)
        names = lambda field: ", ".join(  # noqa: E731
            sorted({str(getattr(c.config, field)) for c in group})
        )
        rows.append(
            f"| {design} | {family} | {names('controller')} | {names('preset')} | {names('seed')} "
            f"| {len(group)} | {100 * harm:.2f} | {lowest(gains)} "
            f"| {'–' if keep is None else f'{100 * keep:.2f}'} "
            f"| {lowest(ranks)} | {100 * low:.1f}–{100 * high:.1f} "
            f"| {sum(not c.misses() for c in group)} |"
        )
    return "\n".join(rows) + "\n"


def tally(found: list[Cell]) -> str:
    """How many of ``found`` meet every target, and how many miss each."""
    counts = {}
    for cell in found:
        for miss in cell.misses():
            counts[miss] = counts.get(miss, 0) + 1
    met = sum(not cell.misses() for cell in found)
    missing = ", ".join(f"{name} {n}" for name, n in sorted(counts.items())) or "none"
    return (
        f"{met} of {len(found)} cells meet every target; cells missing each: "
        f"{missing}.\n"
    )


TARGETS = (
    f"Targets: harmful ≤ {100 * HARM_TARGET:g} %, captured gain ≥ {GAIN:g}, keeps π_s ≤ "
    f"{100 * KEEP:g} % of the faults where a candidate beats it, every forecast's "
    f"Spearman ≥ {SPEARMAN:g}, every interval's coverage "
    f"{100 * COVERAGE[0]:g}–{100 * COVERAGE[1]:g} %, and on LQR's "
    f"rotation_scale_random cells a positive rate {100 * OVER_PLAIN:g} points over "
    "plain's with no more harm."
)


def render(folders: list[Path], argv: list[str]) -> str:
    """The scorecard of the sweeps below ``folders`` as a Markdown page that names the
    command (``argv``, the module's arguments) that made it.

    Raises:
        ValueError: if no finished strategy sweep is below ``folders``.
    """
    found = cells(folders)
    if not found:
        names = ", ".join(map(str, folders))
        raise ValueError(f"no finished strategy sweep below {names}")
    command = shlex.join(["python", "-m", "jaxtransfer.experiments.scorecard", *argv])
    return (
        f"# Safe adaptation: the targets by cell\n\nMade by `{command}`.\n{TARGETS}\n\n"
        + tally(found)
        + "\n## The worst cell of each design\n\n"
        + worst_by_design(found)
        + "\n## Every cell\n\n"
        + table(found)
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "folders", type=Path, nargs="+", help="sweep folders or parents"
    )
    parser.add_argument("--out", type=Path, help="write the table here (Markdown)")
    argv = sys.argv[1:] if argv is None else argv
    args = parser.parse_args(argv)
    missing = [str(f) for f in args.folders if not f.is_dir()]
    if missing:
        parser.error(f"not a folder: {', '.join(missing)}")
    try:
        text = render(args.folders, argv)
    except ValueError as error:
        parser.error(str(error))
    if args.out is None:
        sys.stdout.write(text)
    else:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
