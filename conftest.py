"""Suite-wide JAX strictness (equinox's conftest): no silent dtype or rank promotion."""

import atexit
import importlib.util
import os
import shutil
import sys
import tempfile
from pathlib import Path

os.environ.setdefault(
    "OPENBLAS_NUM_THREADS", "1"
)  # small SciPy solves under contention

# One persistent compilation cache for the whole run, empty at its start: the tests,
# both xdist workers (which inherit this environment) and the CLI processes the
# tests start share the programs they compile, and none reads or fills the user's
# own cache (~/.cache/jaxtransfer/jax), so a run's time does not depend on it.
if "PYTEST_XDIST_WORKER" not in os.environ and not os.environ.get(
    "JAX_COMPILATION_CACHE_DIR"
):
    _cache = tempfile.mkdtemp(prefix="jaxtransfer-tests-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_dtype_promotion", "strict")
jax.config.update("jax_numpy_rank_promotion", "raise")

# The brax and gymnasium adapters subclass their libraries' Env, so importing them (as
# --doctest-modules does) needs those optional extras; their tests skip without them.
collect_ignore = [
    f"jaxtransfer/adapters/{name}.py"
    for name in ("brax", "gymnasium")
    if not importlib.util.find_spec(name)
]


@pytest.fixture
def refused(capsys):
    """``refused(argv)``: run the CLI in this process on arguments it must refuse;
    checks exit code 2 and returns the last line of its stderr."""
    from jaxtransfer.cli import main

    def run(argv: list[str]) -> str:
        try:
            code = main(argv)
        except SystemExit as exit_:  # argparse's own errors
            code = exit_.code
        assert code == 2
        return capsys.readouterr().err.strip().splitlines()[-1]

    return run


@pytest.fixture(scope="module")
def benchmark_script():
    """``benchmark_script(name)``: the module ``benchmarks/<name>.py`` (the benchmarks
    are scripts beside their ``_common``, not a package)."""
    folder = str(Path(__file__).resolve().parent / "benchmarks")
    sys.path.insert(0, folder)
    try:
        yield importlib.import_module
    finally:
        sys.path.remove(folder)
