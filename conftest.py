"""Suite-wide JAX strictness (equinox's conftest): no silent dtype or rank promotion."""

import os

os.environ.setdefault(
    "OPENBLAS_NUM_THREADS", "1"
)  # small SciPy solves under contention

import jax  # noqa: E402

jax.config.update("jax_numpy_dtype_promotion", "strict")
jax.config.update("jax_numpy_rank_promotion", "raise")
