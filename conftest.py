"""Suite-wide JAX strictness (equinox's conftest): no silent dtype or rank promotion."""

import importlib.util
import os

os.environ.setdefault(
    "OPENBLAS_NUM_THREADS", "1"
)  # small SciPy solves under contention

import jax  # noqa: E402

jax.config.update("jax_numpy_dtype_promotion", "strict")
jax.config.update("jax_numpy_rank_promotion", "raise")

# The brax adapter subclasses brax.envs.Env, so importing it (as --doctest-modules does)
# needs brax, an optional extra; its tests skip themselves without it.
collect_ignore = [] if importlib.util.find_spec("brax") else ["jaxtransfer/adapters/brax.py"]
