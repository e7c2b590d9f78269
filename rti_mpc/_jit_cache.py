"""Numba's on-disk cache, renewed where the jitted sources changed since it was written.

Numba keys a cached function to the content of its own source file only, but a compiled
function holds copies of what it calls from other modules: the fused feedback calls the
kernels of every module here, ``phases`` calls ``dynamics`` and ``costs``, the models'
functions call each other. After a change to a callee's file alone (an edit, a checkout,
an upgrade that leaves the old ``__pycache__`` behind) the caller's cache would go on
serving the old callee, and the fused feedback would no longer be the layers' path.

So a digest of all the jitted packages' sources (``_kernels`` and ``models``) is kept in
each of their cache folders; where it differs, or is missing, the folder's cache files
are removed before anything is compiled or loaded, and numba compiles afresh, once.
``rti_mpc/__init__.py`` imports this module first, which does that at its import (a
model is compiled while the package imports).
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Iterable

JITTED_PACKAGES = ("_kernels", "models")
"""The subpackages of rti_mpc with numba functions (whose caches hold each other's code)."""
STAMP = "rti_mpc_sources.sha256"
"""The digest's file in each cache folder."""
_CACHE_SUFFIXES = (".nbi", ".nbc")


def _package_root() -> Path:
    return Path(__file__).resolve().parent


def sources_digest(root: Path) -> str:
    """SHA-256 of the names and contents of every ``*.py`` of the jitted packages under ``root``."""
    digest = hashlib.sha256()
    for package in JITTED_PACKAGES:
        for path in sorted((root / package).glob("*.py")):
            digest.update(f"{package}/{path.name}\0".encode())
            digest.update(path.read_bytes())
            digest.update(b"\0")
    return digest.hexdigest()


def cache_folders(root: Path) -> list[Path]:
    """Where numba may keep the caches of the jitted packages under ``root``.

    Its own locators decide: the folder ``NUMBA_CACHE_DIR`` names, the package's
    ``__pycache__`` and the user-wide cache (for a read-only installation). A numba
    whose locators differ gives the ``__pycache__`` folders alone.
    """
    folders = [root / package / "__pycache__" for package in JITTED_PACKAGES]
    try:
        from numba.core import caching

        def anchor() -> None:  # numba's locators read a function's first line only
            pass

        for package in JITTED_PACKAGES:
            source = str(root / package / "__init__.py")
            for locator in (caching.UserProvidedCacheLocator, caching.UserWideCacheLocator):
                if locator is caching.UserProvidedCacheLocator and not caching.config.CACHE_DIR:
                    continue
                folders.append(Path(locator(anchor, source).get_cache_path()))
    except (AttributeError, ImportError, OSError, TypeError):
        pass
    return list(dict.fromkeys(folders))


def renew_stale_caches(folders: Iterable[Path] | None = None, root: Path | None = None) -> list[Path]:
    """Empty each cache folder whose stamp is not the sources' digest; the folders emptied.

    ``root``: the package whose sources count (default: this rti_mpc); ``folders``: the
    cache folders (default: :func:`cache_folders`). A missing folder inside ``root`` is
    made, stamped (it holds nothing old); one elsewhere is left to numba, and emptied
    once numba has made it. A folder that cannot be read or written (a read-only
    installation) is left as it is: numba then caches elsewhere.
    """
    root = _package_root() if root is None else root
    try:
        digest = sources_digest(root)
    except OSError:
        return []
    renewed = []
    for folder in cache_folders(root) if folders is None else folders:
        stamp = folder / STAMP
        try:
            if not folder.is_dir():
                if root not in folder.parents:
                    continue
                folder.mkdir()
            elif stamp.is_file() and stamp.read_text() == digest:
                continue
            for path in folder.iterdir():
                if path.suffix in _CACHE_SUFFIXES:
                    path.unlink(missing_ok=True)
            stamp.write_text(digest)
        except OSError:
            continue
        renewed.append(folder)
    return renewed


renew_stale_caches()
