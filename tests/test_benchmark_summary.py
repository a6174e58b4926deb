"""benchmarks/summarize.py renders results/benchmarks.md from whatever JSON is there.

The benchmarks themselves are not tests (they take hours); their summary is pure and
fast, so it is checked here: every target row is present, absent or older JSON files
read "not measured" instead of failing, and loaded figures are marked.
"""

import json
from pathlib import Path

import pytest

RESULTS = Path(__file__).resolve().parents[1] / "results"


@pytest.fixture(scope="module")
def summarize(benchmark_script):
    return benchmark_script("summarize")


def target_rows(text: str) -> dict[int, str]:
    rows = {}
    for line in text.splitlines():
        cells = line.split(" | ")
        if line.startswith("| ") and cells[0][2:].isdigit():
            rows[int(cells[0][2:])] = line
    return rows


def test_without_json_every_target_is_not_measured(summarize, tmp_path):
    rows = target_rows(summarize.render(tmp_path))
    assert sorted(rows) == list(range(1, 11))
    assert all("| not measured |" in row for row in rows.values())


def test_an_older_json_is_not_measured_and_named(summarize, tmp_path):
    (tmp_path / "lqr_sweep.json").write_text(
        json.dumps({"command": "old", "systems": {}})
    )
    text = summarize.render(tmp_path)
    rows = target_rows(text)
    for number in (2, 3, 4, 6):
        assert "not measured" in rows[number] and "'library'" in rows[number]
    assert "written by an older version" in text


def test_the_committed_results_render(summarize):
    text = summarize.render(RESULTS / "benchmarks")
    assert sorted(target_rows(text)) == list(range(1, 11))


def test_load_marks(summarize):
    assert summarize.load_mark(0.8, [1.1, 1.0, 0.9]) == "load 0.8-1.1"
    assert summarize.load_mark(1.2, 1.6) == "load 1.2-1.6, **loaded**"
    assert summarize.load_mark() == "load not recorded"


def test_compile_profile_renders_one_row_per_profile(summarize, tmp_path):
    row = {"s": 20.0, "load_start": 0.5, "load_end": 2.0, "import_s": 4.0}
    row |= {"context_s": 5.0, "lower_s": 2.0, "compile_s": 4.0, "first_run_s": 0.1}
    row |= {"warm_s": 0.05, "stablehlo_mb": 0.13, "hlo_mb": 0.41, "while_loops": 4}
    result = {"command": "python benchmarks/compile_profile.py", "faults": 8}
    # Profiles from before peak RSS was recorded render without it.
    result |= {"profiles": {"temperature/none": row | {"peak_rss_mb": 512.5}}}
    result["profiles"]["cartpole/all"] = row
    (tmp_path / "compile_profile.json").write_text(json.dumps(result))
    lines = summarize.render(tmp_path).splitlines()
    rows = [
        line
        for line in lines
        if line.startswith(("| temperature/none", "| cartpole/all"))
    ]
    assert len(rows) == 2
    assert rows[0].startswith("| temperature/none | 20.0 | 4.0 | 5.0 | 2.0 | 4.0 |")
    assert rows[0].endswith("| 0.13 | 0.41 | 4 | 512.5 | load 0.5-2.0, **loaded** |")
    assert rows[1].endswith("| 4 | not recorded | load 0.5-2.0, **loaded** |")


def test_provenance_names_the_host_reference_where_recorded(summarize):
    result = {
        "command": "python benchmarks/x.py",
        "load_start": [0.5],
        "load_end": [0.6],
    }
    assert summarize.provenance(result).endswith("; host reference not recorded)")
    result["host_reference"] = {"python_loop_s": 0.21, "scipy_care_s": 0.3}
    text = summarize.provenance(result)
    assert text.endswith("; host reference: Python loop 0.21 s, SciPy CAREs 0.3 s)")


@pytest.mark.parametrize(
    "config, message",
    [
        ('{"buffer_episode": 1}', "['buffer_episode'] are not SweepConfig fields"),
        ("[1]", "must be a JSON object"),
        ('{"buffer_episodes": 0}', "buffer_episodes must be an integer >= 1"),
    ],
)
def test_compile_profile_refuses_a_config_no_chunk_takes(
    benchmark_script, monkeypatch, capsys, config, message
):
    compile_profile = benchmark_script("compile_profile")
    argv = ["compile_profile.py", "--systems", "spring_mass", "--config", config]
    monkeypatch.setattr("sys.argv", argv)
    with pytest.raises(SystemExit) as raised:
        compile_profile.main()
    assert raised.value.code == 2 and message in capsys.readouterr().err


def test_compile_profile_refuses_a_strategy_the_controller_lacks(
    benchmark_script, monkeypatch, capsys
):
    compile_profile = benchmark_script("compile_profile")
    argv = ["compile_profile.py", "--systems", "spring_mass", "--controllers", "mpc"]
    monkeypatch.setattr("sys.argv", [*argv, "--strategies", "none", "refined"])
    with pytest.raises(SystemExit) as raised:
        compile_profile.main()
    error = capsys.readouterr().err
    assert raised.value.code == 2
    assert "strategy 'refined' is not defined for the mpc controller" in error


def test_compile_profile_names_mpc_profiles_apart_from_lqr_ones(benchmark_script):
    name = benchmark_script("compile_profile").profile_name
    assert [name("lqr", "none"), name("lqr", "all")] == ["none", "all"]
    assert [name("mpc", "none"), name("mpc", "all")] == ["mpc", "mpc/all"]


def test_hlo_anatomy_finds_each_loop_and_what_its_body_reaches(benchmark_script):
    import jax
    import jax.numpy as jnp

    anatomy = benchmark_script("hlo_anatomy")

    def program(x):
        def outer(carry, _):
            inner = jax.lax.scan(
                lambda c, _: (jnp.sin(c) * 2.0, None), carry, length=50
            )
            return inner[0] + 1.0, None

        return jax.lax.scan(outer, x, length=40)[0]

    text = jax.jit(program).lower(jnp.ones(8)).compile().as_text()
    result = anatomy.anatomy(text, 5)
    assert result["hlo_mb"] == round(len(text) / 1e6, 3)
    assert len(result["loops"]) == 2
    outer, inner = result["loops"]  # largest first: the outer body holds the inner
    assert outer["mb"] > inner["mb"] > 0
    assert "while" in inner["op_name"] and "while" in outer["op_name"]
    assert sum(row["share"] for row in result["lines"].values()) == pytest.approx(
        1.0, abs=0.01
    )
