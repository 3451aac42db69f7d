"""What each kind of process imports: none loads a heavy library its role never calls. Many processes start
per run and per sweep (robots, pool and Dask workers, one per ``rac`` command), so an import that is not needed
is paid many times: scipy.linalg alone is about 0.2 CPU s, matplotlib and scipy.stats about 1 s together."""

from __future__ import annotations

import subprocess
import sys

import pytest

ROLES = [  # what the role imports, the packages it must not load
    ("log tools", ["world.cli", "world.analysis.summary", "world.analysis.summary_text"], ["scipy", "matplotlib"]),
    ("sweep point worker", ["world.experiments.sweeps"], ["matplotlib", "scipy.stats", "scipy.optimize"]),
    ("world and lockstep", ["world.nodes.world_process", "world.sim.lockstep"], ["matplotlib", "scipy.optimize"]),
    # a robot's LAPACK comes from scipy's compiled modules alone (agents/lapack.py), not the scipy.linalg package
    (
        "robot",
        ["agents.runtime", "protocol.zenoh_transport"],
        ["matplotlib", "scipy.spatial", "shapely", "scipy.linalg", "scipy._lib"],
    ),
]


def loaded(modules: list[str], packages: list[str]) -> list[str]:
    """Which of ``packages`` a fresh interpreter has loaded after importing ``modules``."""
    probe = (
        f"import sys\nfor m in {modules!r}: __import__(m)\nprint(' '.join(p for p in {packages!r} if p in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60, check=True)
    return out.stdout.split()


@pytest.mark.processes  # a fresh interpreter: this one has imported everything
@pytest.mark.parametrize("role, modules, heavy", ROLES, ids=[r[0] for r in ROLES])
def test_a_process_loads_no_library_its_role_never_calls(role, modules, heavy):
    assert loaded(modules, heavy) == [], role


@pytest.mark.processes
def test_the_probe_sees_a_library_that_is_loaded():
    """The check can fail: the plotting module does load matplotlib, and the truth loads scipy."""
    assert loaded(["world.analysis.plots", "world.sim.truth"], ["matplotlib", "scipy", "shapely"]) == [
        "matplotlib",
        "scipy",
    ]
