"""Numba's cache renewed where the jitted sources changed (``rti_mpc/_jit_cache.py``).

Numba keys a cached function to its own file's content, but a compiled kernel holds
copies of the kernels it calls from other modules. The reference for the end-to-end case
is the edited source itself: a copy of the package whose callee (in another module than
its caller) is changed between two processes must run the changed callee in the second.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numba
import pytest

import rti_mpc
from rti_mpc import _jit_cache as J

PACKAGE = Path(rti_mpc.__file__).resolve().parent


def _tree(tmp_path: Path) -> Path:
    root = tmp_path / "pkg"
    for package in J.JITTED_PACKAGES:
        (root / package / "__pycache__").mkdir(parents=True)
        (root / package / "a.py").write_text("x = 1\n")
        for name in ("a.f-3.py311.nbi", "a.f-3.py311.1.nbc", "a.cpython-311.pyc"):
            (root / package / "__pycache__" / name).write_text("cached")
    return root


def _cached(root: Path) -> dict[str, list[str]]:
    return {package: sorted(p.name for p in (root / package / "__pycache__").iterdir()
                            if p.name != J.STAMP)
            for package in J.JITTED_PACKAGES}


def test_caches_of_unknown_provenance_go_and_a_stamp_comes(tmp_path):
    root = _tree(tmp_path)
    folders = [root / package / "__pycache__" for package in J.JITTED_PACKAGES]
    assert J.renew_stale_caches(folders, root) == folders
    # numba's files removed, Python's bytecode kept
    assert _cached(root) == {package: ["a.cpython-311.pyc"] for package in J.JITTED_PACKAGES}
    assert all((folder / J.STAMP).read_text() == J.sources_digest(root) for folder in folders)


def test_unchanged_sources_keep_their_caches(tmp_path):
    root = _tree(tmp_path)
    folders = [root / package / "__pycache__" for package in J.JITTED_PACKAGES]
    J.renew_stale_caches(folders, root)
    (folders[1] / "b.g-9.py311.nbi").write_text("cached")  # compiled since
    assert J.renew_stale_caches(folders, root) == []
    assert "b.g-9.py311.nbi" in _cached(root)["models"]


@pytest.mark.parametrize("changed", J.JITTED_PACKAGES)
def test_a_change_in_either_package_renews_both(tmp_path, changed):
    root = _tree(tmp_path)
    folders = [root / package / "__pycache__" for package in J.JITTED_PACKAGES]
    J.renew_stale_caches(folders, root)
    for folder in folders:
        (folder / "b.g-9.py311.nbi").write_text("cached")
    (root / changed / "a.py").write_text("x = 2\n")
    assert J.renew_stale_caches(folders, root) == folders
    assert all("b.g-9.py311.nbi" not in names for names in _cached(root).values())


def test_a_missing_folder_inside_the_package_is_made_stamped_one_elsewhere_left(tmp_path):
    root = tmp_path / "pkg"
    (root / "_kernels").mkdir(parents=True)
    inside, elsewhere = root / "_kernels" / "__pycache__", tmp_path / "user-cache" / "_kernels"
    # inside: numba's first caches there must not be taken for old ones at the next import
    assert J.renew_stale_caches([inside, elsewhere], root) == [inside]
    assert (inside / J.STAMP).read_text() == J.sources_digest(root)
    assert not elsewhere.exists()
    assert J.sources_digest(tmp_path / "none") == J.sources_digest(tmp_path / "empty")


def test_the_folders_are_numba_s(monkeypatch, tmp_path):
    monkeypatch.setattr(numba.config, "CACHE_DIR", str(tmp_path / "numba-cache"))
    folders = J.cache_folders(PACKAGE)
    assert PACKAGE / "_kernels" / "__pycache__" in folders
    assert PACKAGE / "models" / "__pycache__" in folders
    assert sum(str(f).startswith(str(tmp_path / "numba-cache")) for f in folders) == 2


_PROBE = """
import numpy as np
from rti_mpc import _kernels as K
x = np.zeros((3, 3)); r = np.zeros((3, 3))
table = K.BufferTable(K.PLAN_STALL_BUFFERS, x, r)
print(K.plan_stalls_bound(table.addresses, 0, 1, 0.125, 0.3))
"""


def test_an_edited_callee_in_another_module_is_compiled_anew(tmp_path):
    """phases.plan_stalls_bound calls dynamics.plan_stalls: cached with the first, a second
    process after an edit of dynamics.py alone runs the edited one."""
    copy = tmp_path / "site" / "rti_mpc"
    shutil.copytree(PACKAGE, copy, ignore=shutil.ignore_patterns("__pycache__"))

    def probe() -> str:
        run = subprocess.run([sys.executable, "-c", _PROBE], cwd=tmp_path, capture_output=True,
                             text=True, env={"PYTHONPATH": str(copy.parent), "PATH": ""},
                             timeout=300)
        assert run.returncode == 0, run.stderr
        return run.stdout.strip()

    assert probe() == "False"  # a plan at rest beside a reference at rest: not judged
    assert list((copy / "_kernels" / "__pycache__").glob("phases.plan_stalls_bound*.nbi"))
    dynamics = copy / "_kernels" / "dynamics.py"
    text = dynamics.read_text()
    rule = "    least = share * stage_way\n"
    assert text.count(rule) == 1
    dynamics.write_text(text.replace(rule, "    return True\n" + rule))
    assert probe() == "True"
