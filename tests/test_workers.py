"""Several local worker processes, the persistent compilation cache of the CLI."""

import os
import subprocess
import sys

import numpy as np

from jaxtransfer.experiments import SweepConfig

# The plain sweep, where the LQR experiment also has safe-adaptation strategies.
STRATEGY = (
    ["--strategy", "none"] if "strategy" in SweepConfig.__dataclass_fields__ else []
)


def _own_cache(tmp_path) -> dict:
    """The environment of a CLI that keeps its own compile cache in ``tmp_path``
    (the suite's shared cache, which would take precedence, left out)."""
    env = dict(os.environ, JAXTRANSFER_CACHE_DIR=str(tmp_path / "cache"))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    return env


def _sweep(out, *extra, env=None):
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "jaxtransfer.cli",
            "sweep",
            "--system",
            "temperature",
            "--faults",
            "4",
            "--chunk-size",
            "2",
            *STRATEGY,
            "--out",
            str(out),
            *extra,
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=900,
    )


def _arrays(path):
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


def test_two_workers_give_the_arrays_of_one(tmp_path):
    env = _own_cache(tmp_path)
    one = _sweep(tmp_path / "one", "--workers", "1", env=env)
    two = _sweep(tmp_path / "two", "--workers", "2", env=env)
    assert one.returncode == 0, one.stderr
    assert two.returncode == 0, two.stderr
    ours = _arrays(tmp_path / "two" / "temperature" / "lqr" / "arrays.npz")
    ref = _arrays(tmp_path / "one" / "temperature" / "lqr" / "arrays.npz")
    assert set(ours) == set(ref)
    for key in ref:
        np.testing.assert_array_equal(ours[key], ref[key], err_msg=key)
    assert (tmp_path / "two" / "README.md").exists()
    assert "2 worker processes" in (tmp_path / "two" / "README.md").read_text()
    assert any((tmp_path / "cache").iterdir())  # the CLI filled its compile cache
    pinned = _sweep(tmp_path / "pinned", "--workers", "2", "--pin-workers", env=env)
    assert pinned.returncode == 0, pinned.stderr
    ours = _arrays(tmp_path / "pinned" / "temperature" / "lqr" / "arrays.npz")
    for key in ref:
        np.testing.assert_array_equal(ours[key], ref[key], err_msg=key)
    readme = (tmp_path / "pinned" / "README.md").read_text()
    assert "2 worker processes pinned to one CPU each" in readme


def test_workers_refuse_devices_and_the_cache_can_be_turned_off(tmp_path):
    env = _own_cache(tmp_path)
    proc = _sweep(tmp_path / "a", "--workers", "2", "--devices", "2", env=env)
    assert proc.returncode == 2
    assert "--workers does not combine with --devices" in proc.stderr
    proc = _sweep(tmp_path / "c", "--pin-workers", env=env)
    assert proc.returncode == 2
    assert "--pin-workers applies only with --workers 2 or more" in proc.stderr
    assert not (tmp_path / "c").exists()
    proc = _sweep(tmp_path / "b", "--no-compile-cache", env=env)
    assert proc.returncode == 0, proc.stderr
    assert not (tmp_path / "cache").exists()
