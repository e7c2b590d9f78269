"""Test set-up: the development-only benchmark package (bench/rti_bench) is importable,
and a spy on the dense backend's box kernel."""

import sys
from pathlib import Path

import pytest

import rti_mpc.backends.daqp_backend as daqp_backend

# bench/rti_bench is not installed with rti_mpc; its tests import it from the checkout
BENCH = Path(__file__).resolve().parents[1] / "bench"
if str(BENCH) not in sys.path:
    sys.path.insert(0, str(BENCH))


@pytest.fixture()
def kernel_statuses(monkeypatch):
    """The box kernel's own statuses, call by call (a pass-through spy): a backend test
    that passes with DAQP taking every QP over would prove nothing about the kernel."""
    statuses = []
    kernel = daqp_backend.box_qp.box_feedback_bound

    def spy(*args):
        status, iterations = kernel(*args)
        statuses.append(status)
        return status, iterations

    monkeypatch.setattr(daqp_backend.box_qp, "box_feedback_bound", spy)
    return statuses
