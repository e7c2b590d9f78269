"""Test set-up: the development-only benchmark package (bench/rti_bench) is importable,
and spies on the dense backend's box and soft kernels."""

import sys
from pathlib import Path

import pytest

import rti_mpc.backends.daqp_backend as daqp_backend
from rti_mpc.fused_feedback import FusedFeedback

# bench/rti_bench is not installed with rti_mpc; its tests import it from the checkout
BENCH = Path(__file__).resolve().parents[1] / "bench"
if str(BENCH) not in sys.path:
    sys.path.insert(0, str(BENCH))


def _without_fused_feedback(monkeypatch):
    # a controller's fused feedback calls the kernels from compiled code, past the spies and
    # stand-ins put on their Python names: it is left out (its numbers are the layers'
    # path's to the bit, test_fused_feedback.py)
    monkeypatch.setattr(FusedFeedback, "build", classmethod(lambda cls, controller: None))


@pytest.fixture()
def layers_path(monkeypatch):
    """Controllers feed back through their layers' path, kernel by kernel (no fused feedback)."""
    _without_fused_feedback(monkeypatch)


def _status_spy(monkeypatch, module, name):
    """The statuses a kernel returns, call by call: it is replaced by a pass-through spy."""
    _without_fused_feedback(monkeypatch)
    statuses = []
    kernel = getattr(module, name)

    def spy(*args):
        status, iterations = kernel(*args)
        statuses.append(status)
        return status, iterations

    monkeypatch.setattr(module, name, spy)
    return statuses


@pytest.fixture()
def kernel_statuses(monkeypatch):
    """The box kernel's own statuses, call by call: a backend test that passes with DAQP
    taking every QP over would prove nothing about the kernel."""
    return _status_spy(monkeypatch, daqp_backend.box_qp, "box_feedback_bound")


@pytest.fixture()
def soft_kernel_statuses(monkeypatch):
    """The soft kernel's own statuses, call by call (as above)."""
    return _status_spy(monkeypatch, daqp_backend.soft_qp, "soft_feedback_bound")
