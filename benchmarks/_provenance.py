"""What every benchmark JSON records about the machine it ran on."""

import os
import platform
import sys

import jax
import numpy as np


def machine() -> dict:
    """Platform, cores, jax/numpy/python versions and the JAX devices."""
    return {
        "platform": platform.platform(),
        "processor": platform.processor(),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
        "devices": [str(d) for d in jax.devices()],
        "numpy": np.__version__,
        "python": sys.version.split()[0],
    }
